"""Records of a fit or a design: the Recorder base and its Rerun, USD, plot and report writers."""
