from egopose_pl.recipes.mo2cap2 import main

raise SystemExit(main())
