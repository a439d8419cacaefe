"""Rank-G and Rank-H: listwise rankings of the methods' views (paper section 6,
appendix E); `python -m ipjax.rank`."""
