from services.viewer.service import main

raise SystemExit(main())
