"""The docs' relative links and images point at files that exist (README.md, docs/**/*.md, docs/**/*.html)."""

import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
_FENCE = re.compile(r"^(```|~~~).*?^\1", re.M | re.S)
_CODE = re.compile(r"`[^`\n]*`")
# [text](target) and ![alt](target), target up to the first space or closing parenthesis.
_MD_LINK = re.compile(r"!?\[[^\]\n]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HTML_LINK = re.compile(r"""\b(?:src|href)\s*=\s*["']([^"']+)["']""")


def _pages() -> list[pathlib.Path]:
  docs = ROOT / "docs"
  return [ROOT / "README.md", *sorted(docs.rglob("*.md")), *sorted(docs.rglob("*.html"))]


def _targets(page: pathlib.Path) -> list[str]:
  text = page.read_text(encoding="utf-8")
  if page.suffix == ".html":
    return _HTML_LINK.findall(text)
  text = _CODE.sub("", _FENCE.sub("", text))  # code is not a link
  return _MD_LINK.findall(text) + _HTML_LINK.findall(text)


def _is_relative(target: str) -> bool:
  return not re.match(r"^([a-z][a-z0-9+.-]*:|//|#)", target, re.I)


def broken_links(page: pathlib.Path) -> list[str]:
  """The relative link targets of `page` (anchors and queries dropped) that name no file or folder."""
  bad = []
  for target in _targets(page):
    if not _is_relative(target):
      continue
    path = target.split("#", 1)[0].split("?", 1)[0]
    if path and not (page.parent / path).exists():
      bad.append(target)
  return bad


@pytest.mark.parametrize("page", _pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_files(page):
  assert broken_links(page) == [], f"{page.relative_to(ROOT)}: links to missing files"


def test_link_check_finds_a_broken_link(tmp_path):
  page = tmp_path / "page.md"
  (tmp_path / "there.png").write_bytes(b"")
  page.write_text(
    "[ok](there.png) ![ok](./there.png#x) [web](https://example.org/a) [anchor](#top)\n"
    "[missing](gone.md) ![missing](img/none.png)\n`[code](not-a-link.md)`\n"
    "```\n[fenced](not-a-link-either.md)\n```\n"
  )
  assert broken_links(page) == ["gone.md", "img/none.png"]
