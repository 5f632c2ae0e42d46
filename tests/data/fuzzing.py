"""What the reader fuzz tests share: one read judged, and the cases counted per reader."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

from mapdiffusion.data import DataFormatError


class Tally:
    """Fuzz cases per reader, parsed or refused, reported once a test module is done."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str]] = Counter()

    def expect_clean(
        self, reader: str, read: Callable[[], object], path: Path, assert_valid: Callable[[object], None]
    ) -> None:
        """Read once: a valid result, or a DataFormatError naming ``path`` (or a file in it) and a field."""
        try:
            result = read()
        except DataFormatError as error:
            self.counts[reader, "refused"] += 1
            assert error.field, error
            assert error.path == path or path in error.path.parents, (error.path, path)
            assert str(error).startswith(f"{error.path}: field {error.field!r}: "), str(error)
            return
        self.counts[reader, "parsed"] += 1
        assert_valid(result)

    def report(self, request, module: str) -> None:
        """Write the counts to the terminal (teardown output is captured otherwise)."""
        readers = sorted({r for r, _ in self.counts})
        lines = [
            f"  {r}: {self.counts[r, 'parsed'] + self.counts[r, 'refused']} cases "
            f"({self.counts[r, 'parsed']} parsed, {self.counts[r, 'refused']} refused)"
            for r in readers
        ]
        plugins = request.config.pluginmanager
        reporter, capture = plugins.get_plugin("terminalreporter"), plugins.get_plugin("capturemanager")
        if reporter is not None and capture is not None and lines:
            with capture.global_and_fixture_disabled():
                reporter.write_line(f"\n{module}: fuzz cases per reader")
                for line in lines:
                    reporter.write_line(line)
