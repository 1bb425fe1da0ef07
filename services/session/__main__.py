from services.session.service import main

raise SystemExit(main())
