"""``python -m fingervib``: the console script's entry point (``fingervib.entry``)."""
import sys

from fingervib.entry import main

if __name__ == "__main__":  # importing this module (the layer test does) runs nothing
    sys.exit(main())
