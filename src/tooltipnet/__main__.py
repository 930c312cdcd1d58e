from tooltipnet.cli import main

main()
