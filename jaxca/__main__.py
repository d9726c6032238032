import sys

from jaxca.cli import main

sys.exit(main())
