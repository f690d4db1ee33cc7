"""The attclf subcommands, one thin module each: ``main(argv) -> int``."""
