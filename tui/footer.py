"""The footer of `labvolt tui`: every key of the main screen, on one row or two."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.widgets import Footer


class KeysFooter(Footer):
    """Textual's footer (compact), on two rows when one would not show every key (80 cols):
    a key the operator cannot see is no key. The palette's key (ctrl+p) where it fits."""

    DEFAULT_CSS = """
    KeysFooter.-two-rows { height: 2; layout: grid; grid-columns: auto; grid-gutter: 0 2; }
    KeysFooter.-two-rows FooterKey { margin-right: 0; }
    """
    ONE_ROW_MIN = 101  # the compact footer's width with every key (measured by the tests)

    PALETTE_W = 13  # "^p palette", docked right: where there is room for it

    def _layout(self) -> tuple[bool, bool]:
        """(two rows, the palette key shown) for the app's width now."""
        w = self.app.size.width
        two = w < self.ONE_ROW_MIN
        return two, two or w >= self.ONE_ROW_MIN + self.PALETTE_W

    def compose(self) -> ComposeResult:
        two, palette = self._layout()
        self.set_reactive(Footer.show_command_palette, palette)
        widgets = list(super().compose())
        self.set_class(two, "-two-rows")
        if two:
            keys = [w for w in widgets if not w.has_class("-command-palette")]
            self.styles.grid_size_columns = (len(keys) + 1) // 2
        yield from widgets

    def on_resize(self) -> None:
        if self._layout() != (self.has_class("-two-rows"), self.show_command_palette):
            self.refresh(recompose=True)
