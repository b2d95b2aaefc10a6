"""Qt-free state of the fit panel: the fit layers and the weight forms."""
