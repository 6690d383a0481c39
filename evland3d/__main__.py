import os
import sys

from evland3d.cli import main
from evland3d.signals import interrupted_by

code = main()
if code == 130 and interrupted_by() is not None:
    # the run's own clean-up is done (results written, vehicle held, files closed); what is left is the
    # interpreter's finalisation, whose native destructors can fail for a library the signal interrupted
    # mid-initialisation (Open3D, stopped 0.9 s into its import, ends the process with status 1)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
sys.exit(code)
