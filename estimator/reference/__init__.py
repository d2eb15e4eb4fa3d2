"""Linear reference filters and smoothers: textbook equations as plain functions (filled in below)."""
