"""`python -m roverd` is the `roverd` command."""

from roverd.cli import main

raise SystemExit(main())
