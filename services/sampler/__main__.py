from services.sampler.service import main

raise SystemExit(main())
