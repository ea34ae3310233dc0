"""Public reading API of run files, kept at the import path users have.

``from labctl.store import open_run, list_runs`` is documented in docs/runfile.md; the
owner is :mod:`labctl.core.store.reader`. Project code imports from the owner.
"""

from labctl.core.store.reader import RunRecord, list_runs, open_run

__all__ = ["RunRecord", "list_runs", "open_run"]
