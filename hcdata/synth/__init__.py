"""Licence-free synthetic clothed humans (scan + body + ground-truth parts) for the demo and the
tests; built from the body templates in templates/ (CC BY 4.0). Sits above scans, body and render."""
from .humans import TEMPLATE_NAMES, load_template, make_human, write_human, write_samples

__all__ = ["TEMPLATE_NAMES", "load_template", "make_human", "write_human", "write_samples"]
