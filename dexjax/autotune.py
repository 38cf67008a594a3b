r"""Shipped XLA autotuning results for a user's first run on a known GPU (issue 8).

On a GPU, XLA picks every gemm fusion's Triton tiling by compiling and timing candidates at
compile time. XLA keeps each result in its per-fusion autotune cache, the folder
``xla_gpu_per_fusion_autotune_cache_dir`` that jax puts inside its persistent compile cache:
``<cache>/xla_gpu_per_fusion_autotune_cache_dir/<card>/<key>.pb``. ``<card>`` is a fingerprint of
the card (compute capability, cores, clock, memory bandwidth, L2, cuDNN version) and ``<key>`` a
hash of the fusion's canonical HLO (XLA's docs, "Persisted autotuning"). XLA still compiles every
program from scratch. With the result on disk it looks each tiling up instead of timing the
candidates.

``dexjax/autotune_tables/*.tgz`` holds such results. ``README.md`` there says where each came
from: the run, the card, the jaxlib. ``seed_cache()`` copies the entries the cache lacks into
it before the first compile (``train.autotune_table``: on by default, GPU only). An entry of
another card, another program or another XLA never matches a lookup, so those programs compile
and autotune exactly as they would without the table. An entry never overwrites one the cache
already has.

Measured (bench/README GPU "Session 53", one H100, the ``--gpu-sized`` reach HVAT-SAC 4x run):
- the chunk's cold XLA compile: 38.5 s -> 24.0 s;
- the same tilings (the steady chunk 8.81 / 8.82 s, equal evaluation returns);
- the median seed at 0.9: 60.3 s -> 46.6 s;
and through ``dexjax.train``'s own copy on a slower-compiling H100 host (session 54): the
chunk's compile 56.4-62.8 s -> 31.4-33.0 s, 0.9 at 82.4-90.0 s -> 56.9-60.8 s, every entry
matched and both runs repeated session 53's returns exactly. On an H200 (session 55, its own
table, three machines): the chunk's compile 77.9-79.0 s -> 49.3-54.5 s on the slow machine
that recorded it, 42.0 s -> 25.9 s on a fast one, 0.9 at 63.7 s -> 49.6 s there, every run
returning the recording run's value exactly.

Runs that read a table are reported as "cold compile, shipped autotune table", apart from the
strictly cold figures.

See how many results of a run's cache the tables hold (the rest the runs autotuned themselves):
    python -m dexjax.autotune check --cache "$JAX_COMPILATION_CACHE_DIR"

Record a table from a run's cache (on the card it is for; ``--skip-shipped`` leaves out what
the other shipped tables hold, e.g. to grow a card's table after a run with the tables on):
    python -m dexjax.autotune record --cache "$JAX_COMPILATION_CACHE_DIR" \
        --out dexjax/autotune_tables/NAME.tgz [--skip-shipped]
"""

from __future__ import annotations

import argparse
import os
import re
import tarfile
import warnings
from pathlib import Path

import jax

TABLE_DIR = Path(__file__).resolve().parent / "autotune_tables"
CACHE_SUBDIR = "xla_gpu_per_fusion_autotune_cache_dir"  # jax's folder inside its cache
_ENTRY = re.compile(r"^[0-9a-f]{8,64}/[0-9a-f]{8,64}\.pb$")  # <card>/<key>.pb


def cache_folder() -> Path | None:
    """The autotune folder jax gives XLA, ``<jax_compilation_cache_dir>/``
    ``xla_gpu_per_fusion_autotune_cache_dir``. None when jax keeps none: no persistent compile
    cache (or ``jax_enable_compilation_cache`` off), or ``jax_persistent_cache_enable_xla_caches``
    leaves this cache out."""
    cache = jax.config.jax_compilation_cache_dir
    if not cache or not jax.config.jax_enable_compilation_cache:
        return None
    enabled = jax.config.jax_persistent_cache_enable_xla_caches or ""
    if enabled != "all" and CACHE_SUBDIR not in enabled:
        return None
    return Path(cache) / CACHE_SUBDIR


def seed_cache(table_dir: Path = TABLE_DIR, folder: Path | None = None) -> int:
    """Copies the entries of every ``table_dir/*.tgz`` that ``folder`` lacks into it.

    ``folder`` defaults to ``cache_folder()``. Returns how many entries were copied: 0 without
    a folder or a table. An existing entry is kept as it is (the cache's own results win).
    Each copy is written to a temporary name and renamed, so a concurrent reader never sees
    half a file. A member that is not ``<hex>/<hex>.pb``, a plain file, raises ``ValueError``
    naming the archive and the member, before anything of that archive is written.
    """
    folder = cache_folder() if folder is None else Path(folder)
    if folder is None or not Path(table_dir).is_dir():
        return 0
    copied = 0
    for archive in sorted(Path(table_dir).glob("*.tgz")):
        with tarfile.open(archive, "r:gz") as tar:
            members = [m for m in tar.getmembers() if not m.isdir()]
            for m in members:
                if not (m.isfile() and _ENTRY.match(m.name)):
                    raise ValueError(f"autotune table {archive}: member {m.name!r} is not a "
                                     f"<card>/<key>.pb file")
            for m in members:
                dst = folder / m.name
                if dst.exists():
                    continue
                dst.parent.mkdir(parents=True, exist_ok=True)
                tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
                tmp.write_bytes(tar.extractfile(m).read())
                os.replace(tmp, dst)
                copied += 1
    return copied


def seed_for_run(enabled: bool, backend: str) -> int:
    """``seed_cache()`` when ``train.autotune_table`` is on and the backend is a GPU; 0
    otherwise (the CPU has no autotuning to skip). The table only saves compile time, so a
    cache it cannot write to (``OSError``) is a warning, not the end of the run."""
    if not (enabled and backend == "gpu"):
        return 0
    try:
        return seed_cache()
    except OSError as e:
        warnings.warn(f"dexjax: the shipped autotune table was not copied into the compile "
                      f"cache ({e}); this run's GPU compiles autotune as usual", stacklevel=2)
        return 0


def _cache_entries(folder: Path) -> list[str]:
    """The ``<card>/<key>.pb`` results under an autotune folder, sorted (plain files only)."""
    if not folder.is_dir():
        return []
    return [e for e in sorted(p.relative_to(folder).as_posix() for p in folder.glob("*/*.pb")
                              if p.is_file()) if _ENTRY.match(e)]


def _table_names(table_dir: Path, leave_out: Path | None = None) -> set[str]:
    """The ``<card>/<key>.pb`` names that ``table_dir/*.tgz`` hold (but ``leave_out``)."""
    names: set[str] = set()
    for archive in sorted(Path(table_dir).glob("*.tgz")):
        if leave_out is not None and archive.resolve() == Path(leave_out).resolve():
            continue
        with tarfile.open(archive, "r:gz") as tar:
            names.update(m.name for m in tar.getmembers() if _ENTRY.match(m.name))
    return names


def record(cache: Path, out: Path, skip_tables: Path | None = None) -> int:
    """Packs ``cache``'s autotune results (``<cache>/xla_gpu_per_fusion_autotune_cache_dir``)
    into the table ``out`` (tar.gz, ``<card>/<key>.pb`` members, sorted, no owners or
    times); returns the number of entries. With ``skip_tables`` (a folder of tables), the
    entries another table there holds (any ``*.tgz`` but ``out`` itself) are left out: a run
    with ``train.autotune_table`` on has every shipped table's entries in its cache, other
    cards' too, and only its own card's new results and ``out``'s old ones belong in ``out``.
    Raises ``FileNotFoundError`` when nothing is left to pack."""
    folder = Path(cache) / CACHE_SUBDIR
    entries = _cache_entries(folder)
    if skip_tables is not None:
        other = _table_names(skip_tables, leave_out=out)
        entries = [e for e in entries if e not in other]
    if not entries:
        raise FileNotFoundError(f"no autotune results under {folder}"
                                + (f" that no other table of {skip_tables} holds"
                                   if skip_tables is not None else "")
                                + " (run a GPU program with that compile cache first)")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(out, "w:gz") as tar:
        for e in entries:
            info = tar.gettarinfo(str(folder / e), arcname=e)
            info.uid = info.gid = 0
            info.uname = info.gname = ""
            info.mtime = 0
            with open(folder / e, "rb") as f:
                tar.addfile(info, f)
    return len(entries)


def check(cache: Path, table_dir: Path = TABLE_DIR) -> dict[str, dict[str, int]]:
    """How much of ``cache``'s autotune results the shipped tables cover, after a run.

    Returns, for each card folder ``<card>`` of ``<cache>/xla_gpu_per_fusion_autotune_cache_dir``,
    ``{"entries": n, "from_tables": k, "own": n - k}``: ``from_tables`` counts the entries
    whose ``<card>/<key>.pb`` name is in one of ``table_dir/*.tgz`` (with
    ``train.autotune_table`` on, the ones the table supplied; XLA does not retune an entry it
    finds), ``own`` the ones no table holds, which the cache's runs autotuned themselves
    (programs or cards no table covers; ``record`` packs them into a new table). Empty when
    the cache holds no results.
    """
    folder = Path(cache) / CACHE_SUBDIR
    shipped = _table_names(table_dir)
    report: dict[str, dict[str, int]] = {}
    for name in _cache_entries(folder):
        row = report.setdefault(name.split("/")[0], {"entries": 0, "from_tables": 0, "own": 0})
        row["entries"] += 1
        row["from_tables" if name in shipped else "own"] += 1
    return report


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m dexjax.autotune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="pack a compile cache's autotune results as a table")
    r.add_argument("--cache", required=True, help="the run's JAX compilation cache folder")
    r.add_argument("--out", required=True, help="the table to write (.tgz)")
    r.add_argument("--skip-shipped", action="store_true", help="leave out the entries that "
                   "dexjax's other shipped tables hold (after a run with the tables on)")
    c = sub.add_parser("check", help="after a run: how many of a compile cache's autotune "
                       "results dexjax's tables hold, and how many the runs made themselves")
    c.add_argument("--cache", required=True, help="the run's JAX compilation cache folder")
    args = p.parse_args(argv)
    if args.cmd == "record":
        n = record(Path(args.cache), Path(args.out),
                   TABLE_DIR if args.skip_shipped else None)
        print(f"{args.out}: {n} autotune results")
        return
    report = check(Path(args.cache))
    if not report:
        print(f"{args.cache}: no autotune results (no GPU compile with this cache yet)")
    for card, row in report.items():
        print(f"{card}: {row['entries']} results, {row['from_tables']} in dexjax's tables, "
              f"{row['own']} in none (autotuned by this cache's runs)")
    if any(row["own"] for row in report.values()):
        print("record them for the next cold start: python -m dexjax.autotune record "
              f"--cache {args.cache} --out T.tgz")


if __name__ == "__main__":
    main()
