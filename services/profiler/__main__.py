from services.profiler.service import main

raise SystemExit(main())
