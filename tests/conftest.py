import sys
from pathlib import Path

# Test helpers (e.g. unshipped_objects) live beside the tests.
sys.path.insert(0, str(Path(__file__).parent))
