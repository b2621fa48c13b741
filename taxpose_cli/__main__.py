from taxpose_cli.cli import main

main()
