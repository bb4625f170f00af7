"""``python -m annotate --scan ID ...`` (same command as ``hcdata annotate``)."""
from annotate.cli import main

main()
