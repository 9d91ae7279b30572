"""The loop's image source: simulated frames at the image rate, their confidence maps, and dropouts.

A real system receives frames from the scanner (24 Hz) and must notice when they stop being live: a
frozen frame (the capture card repeats the last one) is bit-identical to its predecessor, which live
frames with electronic noise never are; a black frame has (almost) no signal. :class:`ImageSource`
produces frames from the simulator, injects the dropouts the fault schedule asks for, and tells the
loop whether each frame is live.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from acquisition.ultrasound import UltrasoundSimulator


@dataclass(frozen=True)
class SourcedFrame:
    image: np.ndarray            # (rows, columns) uint8 as delivered
    confidence: np.ndarray       # (rows, columns) float32 confidence map of the delivered image
    valid: bool                  # the frame is live (not frozen, not black)
    coupled: np.ndarray          # (columns,) simulator truth: lines coupled into tissue
    indentation_m: np.ndarray    # (columns,) indentation per line used for the frame, m


class ImageSource:
    """Frames from ``simulator``, confidence maps from ``confidence`` (a callable image -> map).

    Parameters
    ----------
    simulator : the B-mode simulator of the tissue.
    confidence : maps a uint8 image (rows, columns) to its confidence map in [0, 1].
    black_level : a frame whose brightest pixel is at or below this is black.
    """

    def __init__(self, simulator: UltrasoundSimulator, confidence, black_level: int = 8):
        self.simulator = simulator
        self.confidence = confidence
        self.black_level = black_level
        self._last: np.ndarray | None = None
        self._last_confidence: np.ndarray | None = None

    def frame(self, base_T_phantom: np.ndarray, base_T_probe: np.ndarray, contact_indentation_m: np.ndarray,
              rng: np.random.Generator, dropout: str = "none") -> SourcedFrame:
        """Acquire one frame; ``dropout`` "frozen" repeats the last delivered image, "black" sends zeros.

        ``contact_indentation_m`` (columns,) is the contact model's indentation per line (>= 0); where
        it is 0 the line's gap to the skin (which decides gel coupling) comes from the geometry.
        """
        if contact_indentation_m.min() > 0.0:   # no line needs its gap (0.07 ms per frame; most frames of a scan)
            indentation = np.asarray(contact_indentation_m, np.float64)
        else:
            gap = self.simulator.indentation(base_T_phantom, base_T_probe,
                                             max_gap_m=2.0 * self.simulator.params.gel_gap_m)
            indentation = np.where(contact_indentation_m > 0.0, contact_indentation_m, np.minimum(gap, 0.0))
        sim = self.simulator.frame(base_T_phantom, base_T_probe, rng, indentation_m=indentation)
        if dropout == "frozen" and self._last is not None:
            image = self._last
        elif dropout == "black":
            image = np.zeros_like(sim.image)
        else:
            image = sim.image
        # memoryviews compare shape and values as np.array_equal does (1 us instead of 7 us)
        frozen = self._last is not None and memoryview(image) == memoryview(self._last)
        black = int(image.max()) <= self.black_level
        if frozen and self._last_confidence is not None:
            confidence = self._last_confidence
        else:
            confidence = np.asarray(self.confidence(image), np.float32)
        self._last, self._last_confidence = image, confidence
        return SourcedFrame(image=image, confidence=confidence, valid=not (frozen or black),
                            coupled=sim.coupled, indentation_m=sim.indentation_m)
