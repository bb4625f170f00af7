"""``python -m hcmodel`` and ``torchrun ... -m hcmodel train ...``."""
from .cli import app

if __name__ == "__main__":
    app(prog_name="hcmodel")
