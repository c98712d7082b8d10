"""Run the Khronos glTF-Validator on written files and return its issue counts per file.

In:  paths of .glb / .gltf files.
Out: {path: {"path", "numErrors", "numWarnings", "numInfos", "numHints", "truncated",
     "messages", "info", "validator"}} straight from the official validator (npm `gltf-validator`,
     pinned in prep/gltf/validator/package.json), run by `node` through
     prep/gltf/validator/validate.mjs, all files in one node process.
Units: none (the validator reports in the file's own terms).

Where the validator comes from, first match wins:
    $PREP_GLTF_VALIDATOR_DIR  an install prefix holding node_modules/gltf-validator (like
                              .tools), a node_modules folder, or the package folder itself;
                              any version is accepted there.
    <repo>/.tools             installed by INSTALL_COMMAND (the Makefile runs the same line);
                              must match the pinned version, so a stale install is noticed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from collections.abc import Iterable
from pathlib import Path

from prep.errors import PrepError

REPO_ROOT = Path(__file__).resolve().parents[2]
VALIDATOR_SOURCE = Path(__file__).resolve().parent / "validator"
SCRIPT = VALIDATOR_SOURCE / "validate.mjs"
TOOLS_DIR = REPO_ROOT / ".tools"
ENV_DIR = "PREP_GLTF_VALIDATOR_DIR"
PACKAGE = "gltf-validator"

# Run from the repo root. package.json + lockfile are copied rather than installed as a
# folder dependency because `npm install <folder>` symlinks the folder and would put
# node_modules inside the (tracked) source tree; `npm ci` checks the lockfile's integrity.
INSTALL_COMMAND = ("mkdir -p .tools && cp prep/gltf/validator/package.json "
                   "prep/gltf/validator/package-lock.json .tools/ && "
                   "npm ci --prefix .tools --no-audit --no-fund")


def pinned_version() -> str:
    """The gltf-validator version prep/gltf/validator/package.json pins."""
    with open(VALIDATOR_SOURCE / "package.json", encoding="utf-8") as f:
        return json.load(f)["dependencies"][PACKAGE]


def _package_version(package_dir: Path) -> str | None:
    try:
        with open(package_dir / "package.json", encoding="utf-8") as f:
            return json.load(f).get("version")
    except (OSError, ValueError):
        return None


def _find_package() -> tuple[Path | None, str]:
    """(package folder, "") when usable, else (None, why not)."""
    env = os.environ.get(ENV_DIR)
    if env:
        base = Path(env)
        for candidate in (base / "node_modules" / PACKAGE, base / PACKAGE, base):
            if candidate.name == PACKAGE and _package_version(candidate):
                return candidate, ""
        return None, f"${ENV_DIR}={env} holds no {PACKAGE} package"
    package = TOOLS_DIR / "node_modules" / PACKAGE
    found = _package_version(package)
    if found is None:
        return None, (f"the glTF validator is not installed; run from {REPO_ROOT}: "
                      f"{INSTALL_COMMAND}")
    if found != pinned_version():
        return None, (f"{package} is version {found}, prep pins {pinned_version()}; "
                      f"run from {REPO_ROOT}: {INSTALL_COMMAND}")
    return package, ""


def node_executable() -> str | None:
    return shutil.which("node")


def validator_problem() -> str | None:
    """One line saying why validation can't run now, or None when it can."""
    if node_executable() is None:
        return "node is not on PATH; install Node.js (>= 18) to validate glTF output"
    return _find_package()[1] or None


def validator_available() -> bool:
    return validator_problem() is None


def install_validator(timeout: float = 300) -> None:
    """Run INSTALL_COMMAND in the repo root (needs npm and the npm registry)."""
    if shutil.which("npm") is None:
        raise PrepError("npm is not on PATH; install Node.js to get the glTF validator")
    try:
        proc = subprocess.run(INSTALL_COMMAND, shell=True, cwd=REPO_ROOT, timeout=timeout,
                              capture_output=True, text=True)
    except subprocess.TimeoutExpired:
        raise PrepError(f"installing the glTF validator took over {timeout:g} s: "
                        f"{INSTALL_COMMAND}") from None
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise PrepError(f"installing the glTF validator failed ({tail}); command was: "
                        f"{INSTALL_COMMAND}")


def validate_gltf(paths: Iterable[str | os.PathLike], *, max_issues: int = 200,
                  timeout: float | None = None) -> dict[str, dict]:
    """Validate every file; keys are the paths as given (os.fspath).

    A file that can't be read or isn't glTF at all is reported as one error in its own
    entry (codes IO_ERROR / VALIDATOR_REJECTED) rather than raising, so one bad file does
    not hide the others' reports. `max_issues` caps the messages per file (0 = all).
    """
    files = [os.fspath(p) for p in paths]
    if not files:
        return {}
    assert max_issues >= 0, max_issues
    node = node_executable()
    if node is None:
        raise PrepError("node is not on PATH; install Node.js (>= 18) to validate glTF output")
    package, why = _find_package()
    if package is None:
        raise PrepError(why)
    env = dict(os.environ, PREP_GLTF_VALIDATOR_MODULE=str(package.resolve()),
               PREP_GLTF_VALIDATOR_MAX_ISSUES=str(max_issues))
    results: dict[str, dict] = {}
    for batch in _batches(files):
        for f, report in zip(batch, _run_node(node, batch, env, timeout)):
            results[f] = report
    return results


def _batches(files: list[str]) -> Iterable[list[str]]:
    """Split only where the command line could exceed the OS limit (ARG_MAX, about 2 MB
    with the environment on Linux; 32 kB on Windows); normally one node process does all."""
    max_chars = 30_000 if os.name == "nt" else 500_000
    batch: list[str] = []
    size = 0
    for f in files:
        if batch and size + len(f) + 1 > max_chars:
            yield batch
            batch, size = [], 0
        batch.append(f)
        size += len(f) + 1
    if batch:
        yield batch


def _run_node(node: str, files: list[str], env: dict, timeout: float | None) -> list[dict]:
    # Arguments after the script are the script's own, so names like "-x.glb" are safe.
    cmd = [node, str(SCRIPT), *files]
    try:
        proc = subprocess.run(cmd, env=env, capture_output=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise PrepError(f"glTF validation of {len(files)} file(s) took over {timeout:g} s"
                        ) from None
    except OSError as e:
        raise PrepError(f"cannot run node for glTF validation: {e.strerror or e}") from None
    if proc.returncode != 0:
        tail = (proc.stderr.decode("utf-8", "replace").strip().splitlines() or ["(no output)"])
        raise PrepError(f"glTF validator failed (exit {proc.returncode}): {tail[-1]}")
    try:
        doc = json.loads(proc.stdout)
        reports, version = doc["files"], doc["validator"]
    except (ValueError, KeyError, TypeError):
        reports, version = None, None
    if not isinstance(reports, list) or len(reports) != len(files):
        raise PrepError("glTF validator printed no usable JSON report")
    return [dict(r, validator=version) for r in reports]
