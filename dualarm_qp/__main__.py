"""``python -m dualarm_qp``: the same as the ``dualarm-qp`` console script."""

import sys

from dualarm_qp.tools.cli import main

if __name__ == "__main__":
    sys.exit(main())
