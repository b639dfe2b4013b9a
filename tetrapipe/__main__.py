"""`python -m tetrapipe ...`: the `tetrapipe` command."""
from tetrapipe.flows.cli import main

if __name__ == "__main__":
    main()
