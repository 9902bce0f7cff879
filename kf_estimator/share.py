"""Where the package's shared files (config/, bags/) are: the installed share folder or the repo."""
from __future__ import annotations

from pathlib import Path

PACKAGE = "kf_estimator"


def share_path(*parts: str) -> Path:
    """Path of ``parts`` under the package's share folder.

    The ament share folder (``ament_index_python.get_package_share_directory``) when the package
    is installed there and holds the file; otherwise the source tree's root next to the package
    (``<repo>/config/...``). The path returned may not exist (the caller reports that).
    """
    repo = Path(__file__).resolve().parents[1]
    try:
        from ament_index_python.packages import get_package_share_directory

        share = Path(get_package_share_directory(PACKAGE))
    except (ImportError, LookupError, OSError, ValueError):
        share = None
    if share is not None and share.joinpath(*parts).exists():
        return share.joinpath(*parts)
    return repo.joinpath(*parts)
