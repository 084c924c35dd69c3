"""`python -m egopose_pl`: the `egopose` command line (cli.main)."""

from .cli import main

if __name__ == "__main__":
    main()
