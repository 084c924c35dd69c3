from egopose_pl.recipes.unrealego import main

raise SystemExit(main())
