import sys

from sb3_ext.cli import main

sys.exit(main())
