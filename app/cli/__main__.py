import sys

from shapespace.app.cli import main

sys.exit(main())
