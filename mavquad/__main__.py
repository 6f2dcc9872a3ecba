import sys

from mavquad.cli import main

sys.exit(main())
