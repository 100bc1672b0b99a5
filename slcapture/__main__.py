import sys

from slcapture.cli import main

sys.exit(main())
