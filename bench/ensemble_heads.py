"""``proin ensemble-heads`` under its bench name (the code: ``proin_pyg.ensemble_report``)."""
import sys

from proin_pyg.ensemble_report import main

if __name__ == "__main__":
    sys.exit(main())
