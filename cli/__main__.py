import sys

from bucketfill.cli import main

sys.exit(main())
