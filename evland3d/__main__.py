import sys

from evland3d.cli import main

sys.exit(main())
