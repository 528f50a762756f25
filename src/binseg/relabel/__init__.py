"""The label editor: a local web page to correct labelled depth maps (the paper's manual correction).

edits.py: pure functions on label maps; store.py: reading and saving a dataset's scans; app.py: the FastAPI
server on 127.0.0.1; static/: the page (plain HTML/JS/CSS); command.py: `binseg label-editor DIR`.
"""

from binseg.relabel.edits import apply_brush, apply_operations, apply_rectangle, relabel_points

__all__ = ["apply_brush", "apply_operations", "apply_rectangle", "relabel_points"]
