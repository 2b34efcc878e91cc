"""What a user hands in, checked before any FMU loads: scenario files and their schema, every number's bound
(``LIMITS``), table description files, fault entries, identification data and CSV tables, and the TOML reader they
share. Writes nothing. Imports nothing of the other runner subpackages (only ``twin.core``)."""
