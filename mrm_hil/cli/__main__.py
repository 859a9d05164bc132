"""python -m mrm_hil.cli"""

from mrm_hil.cli import main

main()
