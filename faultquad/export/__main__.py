"""``python -m faultquad.export``: the export command line (:mod:`faultquad.export.export`)."""

from faultquad.export.export import main

if __name__ == "__main__":
    raise SystemExit(main())
