"""Building the FMUs and the system packages: ``build`` (the FMI 2.0 FMUs with pythonfmu, and ``build_all``:
every FMU, HLTST.ssp and HLTST.fmu, atomically under the folder's lock), ``fmi3`` (the FMI 3.0 FMUs), ``common``
(what every build shares: source paths, the three FMUs, the build process), ``ssp`` (HLTST.ssp), ``system_fmu``
(HLTST.fmu), ``native`` (the FMUs' C loader) and ``reproducible`` (byte-reproducible archives). May import
``twin.core`` and ``twin.log`` (tests/test_layout.py)."""
