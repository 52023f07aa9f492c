"""`python -m ss3dctl`: the same CLI as the `ss3dctl` script (handy for running a checkout without installing it)."""

from ss3dctl.cli import main

main()
