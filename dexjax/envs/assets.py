"""The one place that finds the MJCF files of dexjax.

The files live in the repository's ``xml/`` folder. ``dexjax/envs/xml`` is a symlink to it, and
``pyproject.toml`` ships ``dexjax/envs/xml/*.xml`` as package data, so the same path, relative to
this module and never to the working directory, works in a source checkout, an editable install
and a wheel (where setuptools copies the files through the link).
"""

from __future__ import annotations

import pathlib

_XML_DIR = pathlib.Path(__file__).resolve().parent / "xml"


def xml_path(name: str) -> str:
    """Absolute path of the MJCF file ``name`` (e.g. ``"hand.xml"``).

    Raises:
      FileNotFoundError: naming the file and the folder searched, listing what is there.
    """
    path = _XML_DIR / name
    if not path.is_file():
        have = sorted(p.name for p in _XML_DIR.glob("*.xml")) if _XML_DIR.is_dir() else []
        raise FileNotFoundError(f"MJCF file {name!r} not found in {_XML_DIR}; available: {have}")
    return str(path)
