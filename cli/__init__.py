"""The `labvolt` command line: the parser and its registry (main), one module a subcommand
(commands/), and how labvolt's own processes are started (launch, fake_child). The top of
the import graph: it uses daemon/, tui/, fake_robot/ and planner/, and none of those
imports it."""
