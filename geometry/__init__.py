"""The lowest layer of the project: frames and polylines (no imports from models/, rules/ or
mpf_train/). ``geometry.frames``: angle wrapping and frame changes (torch or NumPy);
``geometry.polyline``: projection onto polylines (torch)."""
