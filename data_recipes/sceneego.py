from egopose_pl.recipes.sceneego import main

raise SystemExit(main())
