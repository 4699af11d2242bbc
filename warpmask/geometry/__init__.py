"""The cushion's geometry: periodic B-splines, the swept surface (paper Sec. 3, Eq. 1-6), the tetrahedral shell and the
templates placed from landmarks."""
