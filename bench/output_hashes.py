"""Convert the corpus the way tests/test_corpus.py does; print sha256 of every output."""
import hashlib, pathlib, sys, time
root = pathlib.Path(sys.argv[1]); out = pathlib.Path(sys.argv[2])
sys.path.insert(0, str(root))
if __name__ == "__main__":
    try:
        from prep.jobs.batch import run_batch
        from prep.kernel.formats import find_cad_files
        from prep.config.settings import Settings
    except ImportError:
        from prep.batch import run_batch
        from prep.cad import find_cad_files
        from prep.config import Settings
    t = time.time()
    files = find_cad_files([pathlib.Path("/work/shared/cad_corpus")])
    s = Settings(chord_tolerance_mm=0.2, jobs=2, part_timeout_s=420.0, material="brushed_aluminium")
    rep = run_batch(files, out, s, jobs=2)
    for p in rep["parts"]:
        h = hashlib.sha256(pathlib.Path(p["output"]).read_bytes()).hexdigest() if p.get("output") else None
        print(h, p["status"], p.get("guarantee"), pathlib.Path(p["source"]).name)
    print("seconds", time.time() - t, file=sys.stderr)
