from egopose_pl.recipes.coco import main

raise SystemExit(main())
