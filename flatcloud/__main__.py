from flatcloud.cli import main

raise SystemExit(main())
