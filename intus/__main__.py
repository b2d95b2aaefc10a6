"""``python -m intus VERB ...``: the same command line as the ``intus`` console script."""
from intus.app.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
