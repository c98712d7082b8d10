"""Byte identity of prep's outputs across a refactor: sha256 of what `make run` and the corpus
test write, against the hashes recorded before the change.

In:  bench/results/hashes_before.txt (recorded at the commit before the library issue), the
     samples and configs/nightly.yaml, and ../shared/cad_corpus when it is there.
Out: one line per output: "same", "DIFFERENT" or "new", and a count; exit 1 if any differs.
     `--record` prints the hashes in the recorded file's format instead.
Units: none (hashes).

    python bench/output_hashes.py            # compare (about 1 min for make run, 4 more for the corpus)
    python bench/output_hashes.py --no-corpus

The corpus run uses tests/test_corpus.py's settings (0.2 mm, brushed_aluminium, 2 jobs, 420 s
timeout). A file that stops at its time budget (bug22869_Spring.igs) depends on the machine's
speed and is reported, not counted.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CORPUS = REPO.parent / "shared" / "cad_corpus"
RECORDED = REPO / "bench" / "results" / "hashes_before.txt"


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def nightly_hashes(work: Path) -> dict[str, str]:
    """sha256 of every GLB and preview PNG the nightly config writes, by 'out/NAME' path."""
    from prep.config.yaml_file import load_job
    from prep.jobs.batch import run_batch
    from prep.kernel.formats import find_cad_files

    job = load_job(str(REPO / "configs" / "nightly.yaml"))
    out = work / "out"
    run_batch(find_cad_files(list(job.inputs)), out, job.settings, jobs=1)
    found = sorted(out.glob("*.glb")) + sorted((out / "previews").glob("*.png"))
    return {f"out/{p.relative_to(out).as_posix()}": _sha(p) for p in found}


def corpus_hashes(work: Path) -> dict[str, tuple[str | None, str]]:
    """{file name: (sha256 or None, guarantee)} for the corpus at the corpus test's settings."""
    from prep.config.settings import Settings
    from prep.jobs.batch import run_batch
    from prep.kernel.formats import find_cad_files

    settings = Settings.from_options(chord_tolerance_mm=0.2, jobs=2, part_timeout_s=420.0,
                                     material="brushed_aluminium")
    report = run_batch(find_cad_files([CORPUS]), work / "corpus", settings, jobs=2)
    out = {}
    for p in report["parts"]:
        digest = _sha(Path(p["output"])) if p.get("output") else None
        out[Path(p["source"]).name] = (digest, p.get("guarantee"))
    return out


def _recorded() -> tuple[dict[str, str], dict[str, str]]:
    nightly, corpus = {}, {}
    for line in RECORDED.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        cells = line.split()
        if len(cells) == 2:
            nightly[cells[1]] = cells[0]
        else:
            corpus[cells[-1]] = cells[0]
    return nightly, corpus


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-corpus", action="store_true")
    ap.add_argument("--record", action="store_true")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        nightly = nightly_hashes(Path(tmp))
        corpus = corpus_hashes(Path(tmp)) if CORPUS.is_dir() and not args.no_corpus else {}
    if args.record:
        for name, digest in nightly.items():
            print(f"{digest}  {name}")
        for name, (digest, guarantee) in corpus.items():
            print(digest, guarantee, name)
        return 0
    want_nightly, want_corpus = _recorded()
    differ = 0
    for name, digest in nightly.items():
        verdict = "new" if name not in want_nightly else ("same" if want_nightly[name] == digest else "DIFFERENT")
        differ += verdict == "DIFFERENT"
        print(f"{verdict:9s} {name}")
    for name, (digest, guarantee) in corpus.items():
        verdict = "new" if name not in want_corpus else ("same" if want_corpus[name] == digest else "DIFFERENT")
        timed = guarantee == "budget_time"
        if verdict == "DIFFERENT" and timed:
            verdict = "differs (time budget: machine-dependent)"
        else:
            differ += verdict == "DIFFERENT"
        print(f"{verdict:9s} corpus/{name}")
    print(f"{differ} different of {len(nightly) + len(corpus)} outputs")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
