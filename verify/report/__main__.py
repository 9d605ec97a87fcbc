"""``python -m verify.report CERT.json MODEL.pt -o report.html`` (see :mod:`verify.commands._report`)."""
import sys

from verify.commands._report import main

sys.exit(main())
