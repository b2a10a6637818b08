"""Camera model, transforms, triangulation and one-view pose: pure geometry over numpy arrays."""
