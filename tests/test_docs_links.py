"""The documentation a clone ships with is whole: every relative Markdown link and image in
README.md, docs/*.md and drivers/**/*.md points at a file of the repository, and nothing a user
reads (README.md, docs/, drivers/, mrm_hil/, profiles/) points at the specification folder the
project was built against, which a clone does not have.

Links: inline ``[text](target)`` and ``![alt](target)``, reference definitions ``[id]: target``
and HTML ``src=``/``href=``; code (fenced, indented, inline) is not read. A target with a scheme
(http, https, mailto, ...) or only an anchor is skipped; ``#anchor`` and ``?query`` are stripped
from the rest, which is resolved against the file's folder (a leading ``/`` against the
repository's root, as GitHub does) and must exist inside the repository and not be git-ignored
(an ignored file is not in a clone)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------------------- which files
SCANNED_FOR_PRIVATE_FOLDER = ("README.md", "docs", "drivers", "mrm_hil", "profiles")
SKIPPED_DIRS = {"__pycache__", ".git", ".pytest_cache", ".hypothesis"}


def markdown_files() -> list[Path]:
    files = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "drivers").rglob("*.md"))]
    return [f for f in files if f.is_file() and not SKIPPED_DIRS.intersection(f.relative_to(ROOT).parts)]


def text_files(tops=SCANNED_FOR_PRIVATE_FOLDER) -> list[Path]:
    """Every text file under the given tops (binary files, i.e. with a NUL byte, are skipped)."""
    out = []
    for top in tops:
        path = ROOT / top
        candidates = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
        for p in candidates:
            if SKIPPED_DIRS.intersection(p.relative_to(ROOT).parts) or p.suffix in {".pyc", ".so", ".npz", ".png"}:
                continue
            data = p.read_bytes()
            if b"\0" not in data[:8192]:
                out.append(p)
    return out


# --------------------------------------------------------------------------- Markdown parsing
_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})")
_LIST_ITEM = re.compile(r"^\s*(?:[-*+]|\d+[.)])\s")
_INLINE_CODE = re.compile(r"(`+)(?!`)((?:(?!\n[ \t]*\n).)+?)(?<!`)\1(?!`)", re.S)  # within a paragraph
# [text](target "title") and ![alt](target): the text may hold one level of brackets and wrap
# lines; the target is <...> or has no spaces (balanced parentheses allowed)
_INLINE_LINK = re.compile(
    r"!?\[(?:[^\[\]\\]|\\.|\[[^\[\]]*\])*\]"
    r"\(\s*(<[^<>\n]*>|(?:[^\s()\\]|\\.|\([^\s()]*\))*)"
    r"(?:\s+(?:\"[^\"\n]*\"|'[^'\n]*'|\([^()\n]*\)))?\s*\)"
)
# [id]: target "title", alone on its line (with more text after the target it is a paragraph)
_REFERENCE_DEF = re.compile(
    r"^ {0,3}\[(?:[^\]\\]|\\.)+\]:[ \t]*(<[^<>\n]*>|\S+)(?:[ \t]+(?:\"[^\"\n]*\"|'[^'\n]*'|\([^()\n]*\)))?[ \t]*$",
    re.M)
_HTML_LINK = re.compile(r"<(?:a|img|source|link)\b[^>]*?\b(?:href|src)\s*=\s*[\"']([^\"']*)[\"']", re.I)
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")


def prose(text: str) -> str:
    """The text with every code block and code span blanked (same length, same line breaks), so
    that offsets still give line numbers."""
    lines = text.split("\n")
    out, fence, prev_blank, in_list, in_indented = [], None, True, False, False
    for line in lines:
        stripped = line.strip()
        if fence is not None:
            out.append("")
            if re.match(r"^ {0,3}" + re.escape(fence[0]) + "{" + str(len(fence)) + r",}\s*$", line):
                fence = None
            prev_blank = False
            continue
        m = _FENCE.match(line)
        if m:
            fence = m.group(1)
            out.append("")
            continue
        indented = line.startswith("    ") or line.startswith("\t")
        if stripped and indented and (in_indented or (prev_blank and not in_list)):
            in_indented = True  # an indented code block (not a list item's continuation)
            out.append("")
            prev_blank = False
            continue
        if stripped:
            in_indented = False
            if not indented:
                in_list = bool(_LIST_ITEM.match(line))
        prev_blank = not stripped
        out.append(line)
    blanked = "\n".join(out)
    return _INLINE_CODE.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), blanked)


def links(text: str) -> list[tuple[int, str]]:
    """(line, target) of every link and image of a Markdown text, in order."""
    body = prose(text)
    found = []
    for pattern in (_INLINE_LINK, _REFERENCE_DEF, _HTML_LINK):
        for m in pattern.finditer(body):
            found.append((body.count("\n", 0, m.start(1)) + 1, m.group(1)))
    return sorted(found)


def local_target(target: str) -> str | None:
    """The path part of a link to a file of the repository, or None for links elsewhere."""
    target = target.strip()
    if target.startswith("<") and target.endswith(">"):
        target = target[1:-1].strip()
    if not target or target.startswith("#") or _SCHEME.match(target) or target.startswith("//"):
        return None
    path = unquote(re.split(r"[#?]", target, maxsplit=1)[0])
    return path.replace("\\", "") or None


def _ignored(paths: list[Path]) -> set[Path]:
    """The paths git ignores (not in a clone); nothing when git cannot say."""
    if not paths:
        return set()
    try:
        done = subprocess.run(["git", "-C", str(ROOT), "check-ignore", "--no-index", "--stdin"], capture_output=True,
                              text=True, input="\n".join(str(p.relative_to(ROOT)) for p in paths), timeout=60)
    except (OSError, subprocess.SubprocessError):
        return set()
    if done.returncode not in (0, 1):
        return set()
    return {(ROOT / line).resolve() for line in done.stdout.splitlines() if line.strip()}


def broken_links(files: list[Path]) -> list[str]:
    problems, resolved = [], []
    for md in files:
        rel = md.relative_to(ROOT)
        for line, target in links(md.read_text(encoding="utf-8")):
            path = local_target(target)
            if path is None:
                continue
            dest = ((ROOT / path.lstrip("/")) if path.startswith("/") else (md.parent / path)).resolve()
            where = f"{rel}:{line}: ({target})"
            try:
                dest.relative_to(ROOT)
            except ValueError:
                problems.append(f"{where} points outside the repository")
                continue
            if not dest.exists():
                problems.append(f"{where} no such file: {dest.relative_to(ROOT)}")
                continue
            resolved.append((where, dest))
    ignored = _ignored([dest for _, dest in resolved])
    problems += [f"{where} is git-ignored, so not in a clone" for where, dest in resolved if dest in ignored]
    return problems


# ------------------------------------------------------------------------------------ tests
def test_the_link_reader_reads_links_and_skips_code():
    text = ("See [a](docs/A.md#x) and ![b](fig/b.png \"t\"), [c](https://x.org/y) [d](#here)\n"
            "a [wrapped\nlink](e.md) `[no](code.md)`\n\n    [no](indented.md)\n\n"
            "```\n[no](fenced.md)\n```\n- item\n\n    [yes](continued.md)\n"
            "[ref]: <r e f.md>\n<img src=\"html.png\">\n[not.a.ref]: words after it make a paragraph\n"
            "[ref2]: r2.md \"its title\"\n")
    got = [(line, local_target(t)) for line, t in links(text)]
    assert [g for g in got if g[1]] == [(1, "docs/A.md"), (1, "fig/b.png"), (3, "e.md"), (12, "continued.md"),
                                        (13, "r e f.md"), (14, "html.png"), (16, "r2.md")]


def test_every_relative_link_and_image_resolves_to_a_file_of_the_repository():
    files = markdown_files()
    assert ROOT / "README.md" in files
    problems = broken_links(files)
    assert not problems, f"{len(problems)} broken link(s) in the documentation:\n" + "\n".join(problems)


# the folder the project was specified in, beside the repository: ../shared/, shared/METHOD.md, ...
_PRIVATE_FOLDER = re.compile(
    r"\.\.[/\\]shared\b|/work/shared\b|(?<![\w.-])shared[/\\](?:TARGETS|METHOD|DESIGN|PROTOCOLS|hooks)\b", re.I)


def test_nothing_a_user_reads_names_the_private_specification_folder():
    problems = []
    for path in text_files():
        text = path.read_text(encoding="utf-8", errors="replace")
        for m in _PRIVATE_FOLDER.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            problems.append(f"{path.relative_to(ROOT)}:{line}: {m.group(0)!r}")
    assert not problems, ("a clone has no specification folder beside it; say what it says in the project's own "
                          "docs instead:\n" + "\n".join(problems))


def test_the_private_folder_check_sees_each_form():
    for text in ("see ../shared/TARGETS.md", "in shared/METHOD.md §4", "/work/shared", "..\\shared\\DESIGN.md"):
        assert _PRIVATE_FOLDER.search(text), text
    for text in ("a shared VM", "shared memory", "unshared/x", "the shared/exclusive lock"):
        assert not _PRIVATE_FOLDER.search(text), text
