"""From m(t) to flux, and from run folders to the paper's fits and figures."""
