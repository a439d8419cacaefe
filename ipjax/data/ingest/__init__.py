"""Real data in: adapters from the public datasets' formats and a user's own captures to `Scan`s, and
the generation pipeline that turns scans into samples (paper section 5.1, appendix A)."""
