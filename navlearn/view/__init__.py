"""Looking at runs: the rerun viewer and the matplotlib figures."""
