"""The shipped protocols (one per figure of the paper, and a quick start) and DEM scenes, as
package data: ``labflux.shipped`` finds them by name wherever labflux is installed."""

from labflux.tree import refuse_other_tree

refuse_other_tree(__name__, __file__)  # this protocols/ must be the one of labflux's own tree
