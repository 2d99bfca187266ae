from crossview.cli import main

raise SystemExit(main())
