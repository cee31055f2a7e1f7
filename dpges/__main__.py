import sys

from dpges.cli import main

sys.exit(main())
