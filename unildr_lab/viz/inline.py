"""Widgets that still show something where no kernel runs: a live widget with a static image.

:func:`display_with_fallback` displays one output holding two representations: the widget's
view (``application/vnd.jupyter.widget-view+json``), which JupyterLab renders while the kernel
is alive, and a PNG (``image/png``) of the same thing. A page exported without the widget
state (``jupyter nbconvert --to html``; nbconvert's ``WidgetsDataTypeFilter`` drops the widget
view when there is no state) and GitHub's notebook preview show the PNG instead of a blank.
"""

from __future__ import annotations

import base64
import io


def figure_png(fig, dpi: int = 90) -> bytes:
    """A matplotlib figure as PNG bytes (and closed)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def fallback_bundle(widget, png: bytes, text: str = "") -> dict:
    """The display bundle of ``widget`` with ``png`` (bytes) as its static alternative."""
    rep = widget._repr_mimebundle_() or {}
    bundle = dict(rep[0] if isinstance(rep, tuple) else rep)      # (data, metadata) or data
    bundle["image/png"] = base64.b64encode(png).decode("ascii")
    bundle["text/plain"] = text or bundle.get("text/plain", repr(widget))
    return bundle


def display_with_fallback(widget, fallback, text: str = "") -> None:
    """Display ``widget`` live, with ``fallback`` (a matplotlib figure or PNG bytes) as the
    static image of exported pages."""
    from IPython.display import display

    png = fallback if isinstance(fallback, bytes | bytearray) else figure_png(fallback)
    display(fallback_bundle(widget, bytes(png), text), raw=True)
