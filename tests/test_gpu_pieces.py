"""`experiments/gpu_pieces.sh`: the device-side runner of study pieces, with a stub Python.

The stub stands in for `python -m experiments compare`: it writes one file under the `--out`
folder it is given, named after the piece and the `--seed` in COMPARE_ARGS, so the test can
check which work folder and tarball each piece ended up in.
"""
import os
import sys
import subprocess
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STUB = """#!/usr/bin/env bash
out= seed= method=oracle
while [ $# -gt 0 ]; do
  case $1 in --out) out=$2; shift;; --seed) seed=$2; shift;; --methods) method=$2; shift;; esac
  shift
done
mkdir -p "$out/runs/pointer"
echo "$seed" > "$out/runs/pointer/$method-seed$seed.csv"
"""


@pytest.fixture
def stub(tmp_path):
    py = tmp_path / "stub-python"
    py.write_text(STUB)
    py.chmod(0o755)
    return py


def _env(py, out, **extra):
    """The script's environment: no install, the stub python, work folders and the compile
    cache beside ``out`` (never /tmp/pieces), no nvidia-smi on PATH."""
    env = dict(os.environ, SKIP_INSTALL="1", PY=str(py), OUT=str(out), PATH="/usr/bin:/bin",
               PIECES_DIR=str(out.parent / "work"),
               JAX_COMPILATION_CACHE_DIR=str(out.parent / "cache"), **extra)
    if "TAG" not in extra:
        env.pop("TAG", None)
    return env


def _run(stub, out, tag, seed, *specs):
    env = _env(stub, out, TAG=tag, COMPARE_ARGS=f"--gpu-sized --seed {seed}")
    return subprocess.Popen(["bash", "experiments/gpu_pieces.sh", *specs], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _members(tgz):
    with tarfile.open(tgz) as t:
        return sorted(m.name for m in t.getmembers() if m.isfile())


def test_two_tagged_invocations_share_a_call_without_mixing_their_pieces(stub, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    a = _run(stub, out, "s3", 3, "pointer:hvat_sac_m4:60")
    b = _run(stub, out, "s4", 4, "pointer:sac:60", "pointer:hvat_sac_m4:60")
    for p in (a, b):
        log, _ = p.communicate(timeout=60)
        assert p.returncode == 0, log
    assert _members(out / "piecess3.tgz") == [
        "manifest.txt", "pointer-hvat_sac_m4.log", "runs/pointer/hvat_sac_m4-seed3.csv"]
    assert _members(out / "piecess4.tgz") == [
        "manifest.txt", "pointer-hvat_sac_m4.log", "pointer-sac.log",
        "runs/pointer/hvat_sac_m4-seed4.csv", "runs/pointer/sac-seed4.csv"]
    card4 = (out / "cards4.txt").read_text()
    assert "pointer sac rc=0" in card4 and "pointer hvat_sac_m4 rc=0" in card4
    assert "rc=0" in (out / "cards3.txt").read_text()
    assert "compile cache" in card4 and (out.parent / "cache").is_dir()
    assert not (out / "pieces.tgz").exists()


def test_untagged_run_keeps_the_old_names_and_a_cut_piece_reports_its_limit(tmp_path):
    slow = tmp_path / "slow-python"
    slow.write_text("#!/usr/bin/env bash\nsleep 5\n")
    slow.chmod(0o755)
    out = tmp_path / "out"
    out.mkdir()
    r = subprocess.run(["bash", "experiments/gpu_pieces.sh", "reach:sac:1"], cwd=REPO,
                       env=_env(slow, out),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "pieces.tgz").exists()
    assert "reach sac rc=124" in (out / "card.txt").read_text()


PY_STUB = """#!/usr/bin/env bash
echo "args=$* serial=${SERIAL:-} xla=${XLA_FLAGS:-} cache=$JAX_COMPILATION_CACHE_DIR" \\
  >> "$COMPILE_EVENTS"
"""


def _ab_env(tmp_path, arms: str):
    """``bench/gpu_compile_ab.sh``'s environment with the stub python: ``(env, out, ab, cache)``."""
    py = tmp_path / "py"
    py.write_text(PY_STUB)
    py.chmod(0o755)
    out, ab, cache = tmp_path / "out", tmp_path / "ab", tmp_path / "cache"
    out.mkdir()
    env = dict(os.environ, AB_SKIP_INSTALL="1", AB_DIR=str(ab), AB_CACHE=str(cache),
               PYTHON=str(py), OUT=str(out), PATH="/usr/bin:/bin", ARMS=arms)
    return env, out, ab, cache


def test_compile_ab_driver_runs_each_arm_with_its_settings(tmp_path):
    """``bench/gpu_compile_ab.sh``: every arm is one gpu_pieces.sh piece through the compile-
    events wrapper with its own schedule / XLA flag / compile cache (``warm`` reuses
    ``chunk``'s), all packed into one ``ab.tgz``; an unknown arm stops it with rc 2."""
    env, out, ab, cache = _ab_env(
        tmp_path, "chunk all serial at0 warm sac at1 notriton llvmpar llvm16 cublas chunk_2 "
                  "cublas0 lowered cublas0low table nofa bogus")
    r = subprocess.run(["bash", "bench/gpu_compile_ab.sh"], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 2, (r.returncode, r.stderr[-500:])
    assert "unknown arm bogus" in r.stderr, r.stderr[-500:]
    arms = ("chunk", "all", "serial", "at0", "warm", "sac", "at1", "notriton", "llvmpar",
            "llvm16", "cublas", "chunk_2", "cublas0", "lowered", "cublas0low", "table", "nofa")
    lines = {a: (ab / a / "events.jsonl").read_text() for a in arms}
    assert "--precompile all" in lines["all"], lines["all"]
    assert "--serial" in lines["serial"] and "serial=1" in lines["serial"], lines["serial"]
    assert "xla=--xla_gpu_autotune_level=0" in lines["at0"], lines["at0"]
    assert f"cache={cache}/jc_chunk" in lines["warm"], lines["warm"]
    assert "--methods sac " in lines["sac"], lines["sac"]
    assert "xla=--xla_gpu_autotune_level=1" in lines["at1"], lines["at1"]
    assert "xla=--xla_gpu_enable_triton_gemm=false" in lines["notriton"], lines["notriton"]
    par = "--xla_gpu_enable_llvm_module_compilation_parallelism=true"
    assert f"xla={par} cache=" in lines["llvmpar"], lines["llvmpar"]
    assert f"xla={par} --xla_gpu_force_compilation_parallelism=16" in lines["llvm16"], \
        lines["llvm16"]
    assert ("train.model_updates_per_round=200,train.autotune_table=false,"
            "train.triton_gemm=false") in lines["cublas"], lines["cublas"]
    assert "xla_gpu_enable_triton_gemm" not in lines["cublas"], lines["cublas"]  # no XLA_FLAGS
    assert "train.triton_gemm=false" in lines["cublas0"], lines["cublas0"]
    assert "xla=--xla_gpu_autotune_level=0 cache=" in lines["cublas0"], lines["cublas0"]
    assert "--precompile lowered" in lines["lowered"], lines["lowered"]
    assert "--precompile lowered" in lines["cublas0low"], lines["cublas0low"]
    assert "train.triton_gemm=false" in lines["cublas0low"], lines["cublas0low"]
    assert "xla=--xla_gpu_autotune_level=0 cache=" in lines["cublas0low"], lines["cublas0low"]
    assert "xla=--xla_gpu_experimental_enable_fusion_autotuner=false cache=" in lines["nofa"], \
        lines["nofa"]
    # strictly cold but `table` (the shipped autotune table on, the library default)
    assert "autotune_table" not in lines["table"], lines["table"]
    for a in arms:
        if a not in ("table", "sac"):
            assert "train.autotune_table=false" in lines[a], (a, lines[a])
        if a not in ("lowered", "cublas0low"):
            assert "--precompile lowered" not in lines[a], (a, lines[a])
        if not a.startswith("cublas"):
            assert "train.triton_gemm" not in lines[a], (a, lines[a])
    for a in ("chunk", "all", "serial", "at0", "sac", "at1", "notriton", "llvmpar", "llvm16",
              "cublas", "chunk_2", "cublas0", "lowered", "cublas0low", "table", "nofa"):
        assert f"cache={cache}/jc_{a}" in lines[a], (a, lines[a])
        assert "--env-steps 16000" in lines[a], (a, lines[a])
    with tarfile.open(out / "ab.tgz") as t:
        names = {m.name.lstrip("./") for m in t.getmembers() if m.isfile()}
    for a in arms:
        assert f"{a}/pieces.tgz" in names and f"{a}/card.txt" in names, (a, sorted(names))


def test_compile_ab_tuned_arm_seeds_only_the_autotune_results(tmp_path):
    """``tuned``: an emptied compile cache holding nothing but a copy of ``chunk``'s per-fusion
    autotune results (jax's ``xla_gpu_per_fusion_autotune_cache_dir`` inside the cache), and
    the results come back as ``tuned/autotune.tgz``; without a ``chunk`` cache it stops, rc 3."""
    env, out, ab, cache = _ab_env(tmp_path, "tuned")
    r = subprocess.run(["bash", "bench/gpu_compile_ab.sh"], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 3 and "run chunk first" in r.stderr, (r.returncode, r.stderr)
    at = "xla_gpu_per_fusion_autotune_cache_dir"
    (cache / "jc_chunk" / at).mkdir(parents=True)
    (cache / "jc_chunk" / at / "k.textproto").write_text("result")
    (cache / "jc_chunk" / "jit_chunk-abc").write_text("executable")  # must not be copied
    (cache / "jc_tuned").mkdir()
    (cache / "jc_tuned" / "stale").write_text("from an earlier call")
    r = subprocess.run(["bash", "bench/gpu_compile_ab.sh"], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, (r.returncode, r.stderr[-500:])
    line = (ab / "tuned" / "events.jsonl").read_text()
    assert f"cache={cache}/jc_tuned" in line and "train.triton_gemm" not in line, line
    assert "autotune_level" not in line and "--precompile" not in line, line
    files = sorted(p.relative_to(cache / "jc_tuned").as_posix()
                   for p in (cache / "jc_tuned").rglob("*") if p.is_file())
    assert files == [f"{at}/k.textproto"], files
    with tarfile.open(out / "ab.tgz") as t:
        names = {m.name.lstrip("./") for m in t.getmembers() if m.isfile()}
    assert "tuned/autotune.tgz" in names, sorted(names)


def test_compile_ab_record_packs_the_previous_arms_cache_as_a_table(tmp_path):
    """``record``: after an arm, ``dexjax.autotune``'s real ``check`` and ``record`` of that
    arm's compile cache into ``<card>-jaxlib<version>.tgz`` (spaces of the card's name as _),
    copied back with check.txt under ``record/``; the pointer arms ``ptable`` (table on) and
    ``pchunk`` (strictly cold) run the 512-unit model's variant, ``plong`` (table on) for 48 000
    env steps and ``pcap`` as ``plong`` with one LM retry an iteration; ``record`` first
    stops, rc 3."""
    env, out, ab, cache = _ab_env(tmp_path, "record")
    tables = tmp_path / "tables"
    env.update(AB_RECORD_PY=sys.executable, AB_CARD="NVIDIA H200", AB_TABLE_DIR=str(tables))
    r = subprocess.run(["bash", "bench/gpu_compile_ab.sh"], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 3 and "no arm before it" in r.stderr, (r.returncode, r.stderr)
    # a stub python that, like a GPU run, leaves one autotune result in its compile cache
    py = Path(env["PYTHON"])
    py.write_text(PY_STUB + 'd="$JAX_COMPILATION_CACHE_DIR/xla_gpu_per_fusion_autotune_cache_dir'
                  '/0123abcd"; mkdir -p "$d"; echo tiling > "$d/deadbeef.pb"\n')
    env["ARMS"] = "pchunk record ptable plong pcap"
    r = subprocess.run(["bash", "bench/gpu_compile_ab.sh"], cwd=REPO, env=env,
                       capture_output=True, text=True)
    assert r.returncode == 0, (r.returncode, r.stderr[-800:])
    import jaxlib
    name = f"NVIDIA_H200-jaxlib{jaxlib.__version__}.tgz"
    with tarfile.open(tables / name) as t:
        assert [m.name for m in t.getmembers()] == ["0123abcd/deadbeef.pb"]
    check = (ab / "record" / "check.txt").read_text()
    assert f"from pchunk ({cache}/jc_pchunk)" in check, check
    assert "0123abcd: 1 results, 0 in dexjax's tables, 1 in none" in check, check
    assert f"{name}: 1 autotune results" in check, check
    lines = {a: (ab / a / "events.jsonl").read_text()
             for a in ("pchunk", "ptable", "plong", "pcap")}
    for a, line in lines.items():
        assert "--tasks pointer --methods hvat_sac_p512 " in line, (a, line)
        assert ("hvat_sac_p512=hvat_sac:dynamics.angle_prior=true,dynamics.chi=0.0,"
                "dynamics.hidden_size=512,train.model_updates_per_round=200") in line, line
        assert f"cache={cache}/jc_{a}" in line, line
    assert "train.autotune_table=false" in lines["pchunk"], lines["pchunk"]
    assert "autotune_table" not in lines["ptable"], lines["ptable"]
    assert "autotune_table" not in lines["plong"], lines["plong"]
    assert "--env-steps 48000" in lines["plong"], lines["plong"]
    assert "train.model_updates_per_round=200,planner.max_retries=1" in lines["pcap"]
    assert "--env-steps 48000" in lines["pcap"] and "max_retries" not in lines["plong"]
    assert "autotune_table" not in lines["pcap"], lines["pcap"]
    assert "--env-steps 16000" in lines["ptable"] and "--env-steps 16000" in lines["pchunk"]
    with tarfile.open(out / "ab.tgz") as t:
        names = {m.name.lstrip("./") for m in t.getmembers() if m.isfile()}
    assert {f"record/{name}", "record/check.txt", "ptable/autotune.tgz"} <= names, sorted(names)
