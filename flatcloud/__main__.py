from flatcloud.commands import main

raise SystemExit(main())
