from services.targets.service import main

raise SystemExit(main())
