"""Standard locations inside the repository."""

from pathlib import Path

TOOLS_DIR = Path(__file__).resolve().parent.parent  # weights-tools/
REPO_DIR = TOOLS_DIR.parent
FIXTURES_DIR = REPO_DIR / "tests" / "fixtures"
OPT_BPE_DIR = TOOLS_DIR / "data" / "opt-bpe"
