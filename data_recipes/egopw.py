from egopose_pl.recipes.egopw import main

raise SystemExit(main())
