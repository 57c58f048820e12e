"""companion.perception: the skeleton CNN (model, datasets, training, evaluation, inference).

This module imports nothing heavy, so command-line start-up paths may take :data:`SHIPPED_MODEL` from it.
"""

from pathlib import Path

#: The network the app, ``sitl fly`` and ``companion bench-cnn`` use by default. It is package data
#: (``companion/data/models/``, in the wheel: ``pip install .`` needs no checkout), and ``models/skeleton_cnn_v4.pt``
#: in a checkout is a link to it. Nothing downloads weights.
SHIPPED_MODEL = Path(__file__).resolve().parents[1] / "data" / "models" / "skeleton_cnn_v4.pt"
