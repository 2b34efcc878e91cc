"""What a user hands in, checked before any FMU loads: scenario files and their schema, every number's bound
(``LIMITS``), table description files, fault entries, identification data and CSV tables, and what their TOML
reading shares (``toml_text``: reading and parsing a file, the error naming file, key and line, a key's line).
Writes nothing. Imports nothing of the other runner subpackages (only ``twin.core``)."""
