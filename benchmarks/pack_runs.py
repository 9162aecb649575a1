"""Pack the run directories of a curriculum (or sweep) output as slim copies in one .tar.gz.

    python benchmarks/pack_runs.py runs/curriculum_site OUT.tar.gz

Every ``NN_stage`` run directory (and ``best/``) is copied with :func:`training.curriculum.slim_run` (final
model only, no replay memory), plus the top-level JSON / YAML / Markdown / CSV / PNG files, so a GPU run's
models come back small enough to keep under ``benchmarks/results/``.
"""

from __future__ import annotations

import shutil
import sys
import tarfile
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.curriculum import slim_run  # noqa: E402


def main() -> None:
    source, target = Path(sys.argv[1]), Path(sys.argv[2])
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / source.name
        root.mkdir()
        for entry in sorted(source.iterdir()):
            if entry.is_dir() and (entry / "config.yaml").is_file():
                slim_run(entry, root / entry.name)
                print(f"slim copy of {entry}")
            elif entry.is_file() and entry.suffix in (".json", ".yaml", ".md", ".csv", ".png", ".log"):
                shutil.copy2(entry, root / entry.name)
        with tarfile.open(target, "w:gz") as archive:
            archive.add(root, arcname=source.name)
    print(f"wrote {target} ({target.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
