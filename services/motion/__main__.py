from services.motion.service import main

raise SystemExit(main())
