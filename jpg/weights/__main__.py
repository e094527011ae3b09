import sys

from jpg.weights import main

sys.exit(main())
