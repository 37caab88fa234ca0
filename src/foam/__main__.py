import sys

from foam.cli import main

sys.exit(main())
