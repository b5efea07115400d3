"""Figures of the paper, one module per stage; matplotlib with the Agg backend."""

import matplotlib

matplotlib.use("Agg")
