"""`python -m gcs` is `spider-gcs`."""
import sys

from .cli import main

sys.exit(main())
