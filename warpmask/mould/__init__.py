"""The casting mould of a designed cushion: solids, the chamber insert, the build and its checks, the written report."""
