"""companion.perception: the skeleton CNN (model, datasets, training, evaluation, inference).

This module imports nothing heavy, so command-line start-up paths may take :data:`SHIPPED_MODEL` from it.
"""

from pathlib import Path

#: The network the app, ``sitl fly`` and ``companion bench-cnn`` use by default (shipped in ``models/``; nothing
#: downloads weights).
SHIPPED_MODEL = Path(__file__).resolve().parents[2] / "models" / "skeleton_cnn_v4.pt"
