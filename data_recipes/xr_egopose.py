from egopose_pl.recipes.xr_egopose import main

raise SystemExit(main())
