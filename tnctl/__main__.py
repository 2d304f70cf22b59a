import sys

from tnctl.cli import main

sys.exit(main())
