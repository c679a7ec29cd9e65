"""The docs and the code's comments name files that exist: a module that moves takes its mentions along."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).parent.parent
FOLDERS = "farm|sim|record|coordinator|worker|app|benchmarks|tests|configs|deploy|docs"
PATH = re.compile(rf"(?<![\w/.-])((?:{FOLDERS})/[\w/.-]*\w\.(?:pyx|pyi|py|md|toml|json|service|yaml))(?!\w)")
# outputs a command writes, not files of the repository
WRITTEN = {"benchmarks/results/walk-gp.json"}


def _tracked() -> list[Path]:
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / f for f in out.split() if f.endswith((".py", ".md", ".toml")) and "fixtures" not in f]


def test_every_file_the_docs_and_the_code_name_exists():
    missing = []
    for f in _tracked():
        for m in PATH.finditer(f.read_text(errors="replace")):
            name = m.group(1)
            if name not in WRITTEN and not (ROOT / name).exists():
                missing.append(f"{f.relative_to(ROOT)} names {name}")
    assert not missing, "\n".join(missing)


def test_the_record_loader_has_its_documented_home():
    from record import load_run
    from record.reader import load_run as in_its_module

    assert load_run is in_its_module
    assert "record.load_run" in (ROOT / "README.md").read_text()


def test_the_container_image_copies_every_package_the_build_installs():
    import tomllib

    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    dockerfile = (ROOT / "deploy" / "container" / "Dockerfile").read_text()
    copied = set(re.findall(r"^COPY (\w+) \1$", dockerfile, re.M))
    assert set(packages) <= copied, f"the Dockerfile does not copy {sorted(set(packages) - copied)}"
    # the build's own files: without setup.py the image's install would skip the compiled twins
    build_files = {f for line in re.findall(r"^COPY ([^\n]+) \./$", dockerfile, re.M) for f in line.split()}
    assert {"pyproject.toml", "setup.py", "README.md"} <= build_files, build_files
