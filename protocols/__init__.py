"""The shipped protocols (one per figure of the paper, and a quick start) and DEM scenes, as
package data: ``labflux.shipped`` finds them by name wherever labflux is installed."""
