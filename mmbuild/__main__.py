from mmbuild.cli import main

raise SystemExit(main())
