"""Procedural camera sequences with ground truth: the project's embedded demo data and test fixture.

``make_sequence(route, frames, seed)`` builds a route (``routes``) through a world (``world``, with
``textures``) seen by a level pinhole camera (``render``); ``writer.write_sequence`` renders it to a
folder of PNG frames with ``times.txt``, TUM and KITTI ground truth and ``meta.json``
(``pipeline synth``). Everything but the writer is pure numpy, and a seed fixes every byte.
"""

from pipeline.synth.render import Camera, Pose, Renderer
from pipeline.synth.sequence import ROUTE_NAMES, SYNTH_VERSION, Sequence, make_sequence

__all__ = ["ROUTE_NAMES", "SYNTH_VERSION", "Camera", "Pose", "Renderer", "Sequence", "make_sequence"]
