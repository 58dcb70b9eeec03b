# Copyright 2026 PBF spatial control developers
# SPDX-License-Identifier: Apache-2.0
"""Code, docs and tests describe the current design: no work log, no tracker references.

The reasons for a decision and the figures behind it are in ``docs/design-notes.md``; how the
work came about is in git log. So no file in the scanned folders speaks of the work's stops
(an ordinal and the word "stop"), of versions of itself ("until this" and "version"), of
earlier runs or defaults as history ("the previous default", "the last run"), of commits by
hash, or of the issue tracker (the word "issue" and a number). The word "stop" alone is fine:
a demo stops on Ctrl-C. (The planted cases below are split in two strings, so that a plain
grep of this file, such as the team's hook, does not find them.) And a
module docstring says what the module is in a screen or less: :data:`MAX_DOCSTRING_LINES`.
"""

import ast
import bisect
from pathlib import Path
import re
import subprocess
from typing import Iterable, List, Tuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCANNED = ('src', 'tests', 'bench', 'docs', 'config', 'README.md', 'CONTRIBUTING.md')

_ORDINALS = ('first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|last|this|'
             'earlier|previous|later|next')
_COUNTS = 'two|three|four|five|six|seven|eight|nine|ten|[0-9]+'
PATTERNS = (
    ('a stop of the work', rf'\b({_ORDINALS}) stop\b|\bstops? ago\b|\b({_COUNTS}) stops\b'),
    ('a version of the project', r'\b(until|since|before|after|in) (this|that) version\b'),
    ('a change as history', r'\b(before|after|since|until) this change\b|\buntil now\b'
                            r'|\bpreviously\b|\bthe previous default\b|\bthe last run\b'),
    ('a commit', r'\bcommits? `?[0-9a-f]{7,40}\b'),
    ('the issue tracker', r'\bissues? #?[0-9]+|\(issue\b|\b(the|this|that) issue\b'),
)
"""``(what, regular expression)``: what each pattern finds, matched case-insensitively."""

_REGEX = [(what, re.compile(rx, re.IGNORECASE)) for what, rx in PATTERNS]

MAX_DOCSTRING_LINES = 60
"""Longest module docstring [lines]."""


_BREAK = re.compile(r'[ \t]*\n[ \t]*(?:#+|//|\*)?[ \t]*')
"""A line break with the indentation and comment marker of the next line: read as a space."""


def history_references(text: str) -> List[Tuple[int, str, str]]:
    """Return ``(line number, what, matched text)`` of every match in ``text``.

    Line breaks (with the next line's indentation and comment marker) count as spaces, so a
    phrase broken over two lines of a comment or a paragraph is found too, at its first line.
    """
    pieces, breaks, pos, size = [], [], 0, 0
    for m in _BREAK.finditer(text):
        pieces += [text[pos:m.start()], ' ']
        size += m.start() - pos
        breaks.append(size)           # where the space standing for this break is
        size += 1
        pos = m.end()
    pieces.append(text[pos:])
    joined = ''.join(pieces)
    return sorted((1 + bisect.bisect_left(breaks, m.start()), what, m.group(0))
                  for what, regex in _REGEX for m in regex.finditer(joined))


def scanned_files(root: Path = ROOT) -> Iterable[Path]:
    """Yield the text files git tracks (or would add) in :data:`SCANNED`, this file excepted."""
    res = subprocess.run(['git', 'ls-files', '--cached', '--others', '--exclude-standard', '-z',
                          '--', *SCANNED], cwd=root, capture_output=True, check=True)
    for name in sorted(set(res.stdout.decode().split('\0')) - {''}):
        path = root / name
        if path.resolve() == Path(__file__).resolve() or not path.is_file():
            continue
        data = path.read_bytes()
        if b'\0' not in data:
            yield path


def check_files(paths: Iterable[Path]) -> List[str]:
    """Return one ``path:line: what: 'match'`` line per history reference in ``paths``."""
    problems = []
    for path in paths:
        text = path.read_bytes().decode('utf-8', errors='replace')
        problems += [f'{path}:{n}: {what}: {match!r}' for n, what, match in
                     history_references(text)]
    return problems


@pytest.mark.linter
def test_code_docs_and_tests_read_as_the_current_design():
    files = list(scanned_files())
    names = {p.relative_to(ROOT).parts[0] for p in files}
    assert {'src', 'tests', 'bench', 'docs', 'README.md'} <= names   # the scan sees them
    problems = check_files(files)
    assert not problems, 'history or tracker references:\n' + '\n'.join(problems)


def long_module_docstrings(paths: Iterable[Path]) -> List[str]:
    """Return ``path: N lines`` for each Python module whose docstring is too long."""
    out = []
    for path in paths:
        if path.suffix != '.py':
            continue
        doc = ast.get_docstring(ast.parse(path.read_text()), clean=False)
        lines = len(doc.splitlines()) if doc else 0
        if lines > MAX_DOCSTRING_LINES:
            out.append(f'{path}: {lines} lines')
    return out


@pytest.mark.linter
def test_module_docstrings_fit_on_a_screen(tmp_path):
    assert not long_module_docstrings(scanned_files())
    long = tmp_path / 'long.py'
    long.write_text('"""A module.\n' + 'More.\n' * MAX_DOCSTRING_LINES + '"""\n')
    assert long_module_docstrings([long]) == [f'{long}: {MAX_DOCSTRING_LINES + 1} lines']


@pytest.mark.linter
@pytest.mark.parametrize('line', [
    'Since the eighth ' 'stop the plant is calibrated.',
    'The curve was fixed two stops ago.',
    'until this ' 'version the idle time was rounded',
    'The previous default was (1, 1, 2, 3, 5, 8, 5).',
    'Measured in the last run: 12 s.',
    'the voxelizer rejects it (issue ' '6)',
    'what the issue asks for',
    'see Issues 6 and 7',
    'measured after commit `0262cb5`',
    'Previously the bridge wrote no delays.',
    'The absorptivity reached the mesh only until this\n    # version.',   # over two lines
])
def test_the_check_finds_a_planted_reference(tmp_path, line):
    planted = tmp_path / 'planted.py'
    planted.write_text(f'"""A module."""\n\n# {line}\nVALUE = 1\n')
    problems = check_files([planted])
    assert len(problems) == 1 and problems[0].startswith(f'{planted}:3: ')


@pytest.mark.linter
@pytest.mark.parametrize('line', [
    'Ctrl-C, SIGTERM and SIGHUP stop a demo cleanly.',
    'A stop request is handled like SIGINT; the nodes stop in reverse start order.',
    'Each node issues a warning for a short turnaround.',
    'The reader sees either the old file or the complete new one.',
    'Receive time in ns since the epoch.',
])
def test_the_check_leaves_the_word_stop_and_plain_words_alone(tmp_path, line):
    fine = tmp_path / 'fine.md'
    fine.write_text(line + '\n')
    assert check_files([fine]) == []
