import sys

from clients.ros_adapter.cli import main

sys.exit(main())
