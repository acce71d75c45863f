import sys

from dhmlite.cli import main

sys.exit(main())
