from egopose_pl.recipes.mpii import main

raise SystemExit(main())
