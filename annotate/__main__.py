"""``python -m annotate --scan ID ...`` (same command as ``hcdata annotate``)."""
from .cli import main

main()
