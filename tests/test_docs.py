"""The README and the documentation site agree with the code they describe."""

import pathlib
import re

import asmc_jax

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "asmc_jax"
README_MAX_LINES = 250


def _readme_commands() -> list[str]:
  text = (ROOT / "README.md").read_text()
  block = re.search(r"```bash\n(.*?)```", text, re.S)
  assert block, "the README opens with a bash block of its two set-up commands"
  return [line for line in block.group(1).splitlines() if line.strip()]


def test_the_readme_is_a_front_page():
  lines = (ROOT / "README.md").read_text().splitlines()
  assert len(lines) <= README_MAX_LINES, len(lines)
  assert lines[0] == "# asmc-jax"


def test_the_readme_opens_with_the_install_and_the_test_command():
  install, test = _readme_commands()[:2]
  assert "pip install -e '.[test]'" in install and "asmc paper --out" in install
  ci_pytest = [line for line in (ROOT / ".ci/run").read_text().splitlines()
               if line.startswith("python -m pytest")]
  assert ci_pytest == [test.removeprefix(". .venv/bin/activate && ")]


def test_the_readme_links_exist():
  text = (ROOT / "README.md").read_text()
  for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
    if "://" not in target:
      assert (ROOT / target).exists(), target


def _api_modules() -> set[str]:
  found = set()
  for page in (ROOT / "docs/api").glob("*.md"):
    found.update(re.findall(r"^::: (asmc_jax[\w.]*)$", page.read_text(), re.M))
  return found


def test_every_module_has_an_api_page():
  modules = set()
  for path in PACKAGE.rglob("*.py"):
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
      parts = parts[:-1]
    if len(parts) > 1 and parts[1] == "cli":
      continue  # the command line is documented by its --help and the CLI guide
    modules.add(".".join(parts))
  modules.discard("asmc_jax")  # its names are the API index's table
  assert sorted(modules - _api_modules()) == []
  assert sorted(_api_modules() - modules) == []


def test_the_api_index_lists_every_public_name():
  text = (ROOT / "docs/api/index.md").read_text()
  listed = set(re.findall(r"^\| `(\w+)` \|", text, re.M))
  assert listed == set(asmc_jax.__all__)


def test_the_public_names_resolve():
  for name in asmc_jax.__all__:
    assert getattr(asmc_jax, name) is not None, name
