"""The commands (fit, design, batch, ray, compare) and the scene set-up they share; the CLI only parses arguments."""
