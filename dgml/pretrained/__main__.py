"""``python -m dgml.pretrained pack|make ...`` (see :mod:`dgml.pretrained.build`)."""

from dgml.pretrained.build import main

if __name__ == "__main__":
    raise SystemExit(main())
