"""The kit every room uses: frozen configs from TOML with provenance (``config``), Markdown
tables (``tables``) and the statistics (``stats``: paired tests, bootstrap, Holm, power)."""
