import sys

from ssgmt_rt.cli import main

sys.exit(main())
