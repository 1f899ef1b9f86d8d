"""Working with mission recordings after the fact: resume, plots."""
