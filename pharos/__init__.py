"""The `pharos` command line: one entry point whose subcommands come from the project's packages."""
