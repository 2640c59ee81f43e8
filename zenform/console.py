"""The terminal: rich's console, tables, progress bars and error lines.

rich is imported on first use: agent processes never print a table, and
rich is a few MB of every agent's memory otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


class _Console:
    _real: Any = None

    def get(self) -> Any:
        if _Console._real is None:
            from rich.console import Console

            _Console._real = Console(stderr=True)
        return _Console._real

    def __getattr__(self, name: str) -> Any:
        return getattr(self.get(), name)


console: Any = _Console()


def error(text: str, label: str = "error") -> None:
    """Print `label: text` on one line (soft_wrap: rich would break it at 80 columns
    when stderr is no terminal); the text is escaped, so `[x, y, theta]` stays as written."""
    from rich.markup import escape

    console.print(f"[red]{label}:[/red] {escape(text)}", soft_wrap=True)


def warn_all(warnings: tuple[str, ...] | list[str]) -> None:
    """Print each of a scenario's warnings (Scenario.warnings) as a `warning:` line."""
    for w in warnings:
        error(w, label="warning")


def metrics_table(metrics: Mapping[str, Any], title: str) -> Any:
    from rich.table import Table

    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for k in sorted(metrics):
        v = metrics[k]
        if isinstance(v, Mapping):
            continue
        table.add_row(k, f"{v:.4g}" if isinstance(v, float) else str(v))
    return table


def progress_bar() -> Any:
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console.get(),
        transient=False,
    )
