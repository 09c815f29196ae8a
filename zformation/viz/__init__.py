"""What Foxglove and PlotJuggler show of a run: the viewer channels (viewer.py)."""
