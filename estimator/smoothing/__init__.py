"""Post-flight smoothing and consistency: the logged history, RTS, NEES/NIS, consider analysis."""
