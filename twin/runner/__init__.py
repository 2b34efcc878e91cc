"""Runners: everything that reads files, writes results or drives the co-simulation for the CLI."""
