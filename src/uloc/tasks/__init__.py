"""Plain task functions behind the CLI verbs: ``fit(cfg)``, ``test(cfg)``."""

from uloc.tasks.fit import fit
from uloc.tasks.test import test

__all__ = ["fit", "test"]
