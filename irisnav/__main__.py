from irisnav.cli import main

raise SystemExit(main())
