"""What README command 1's set-up leaves: the package without PyTorch.

`scripts/setup.sh` installs numpy and pyarrow, not PyTorch (`--with-torch` adds it): the core
package must import without it, and the layers that need it must say how to get it.
"""

import subprocess
import sys

import pytest

# `sys.modules[name] = None` makes `import name` raise ImportError, as if it were not installed.
WITHOUT_TORCH = "import sys\nsys.modules['torch'] = None\n"


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", WITHOUT_TORCH + code], capture_output=True, text=True)


def test_the_core_package_imports_without_pytorch():
    r = run("import ptpdata\nprint(ptpdata.__version__, ptpdata.Store)")
    assert r.returncode == 0, r.stderr
    assert "Store" in r.stdout


@pytest.mark.parametrize("module", ["ptpdata.torch", "ptpdata.policy"])
def test_the_torch_layers_say_how_to_get_pytorch(module):
    r = run(f"import {module}")
    assert r.returncode != 0
    assert f"{module} needs PyTorch" in r.stderr, r.stderr
    assert "scripts/setup.sh --with-torch" in r.stderr, r.stderr
