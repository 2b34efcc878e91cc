"""``python -m twin.cli`` = the ``twin`` command."""
import sys

from .main import main

sys.exit(main())
