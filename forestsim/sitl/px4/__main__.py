"""``python -m forestsim.sitl.px4``: run a virtual PX4 (:func:`forestsim.sitl.px4.process.main`)."""

import sys

from forestsim.sitl.px4.process import main

sys.exit(main())
