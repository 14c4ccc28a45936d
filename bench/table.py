"""``proin table`` under its bench name (the code: ``proin_pyg.tables``)."""
import sys

from proin_pyg.tables import main

if __name__ == "__main__":
    sys.exit(main())
