"""Mission orchestration (plan, fly, report) and the command line."""
