from egopose_pl.recipes.h36m import main

raise SystemExit(main())
