"""Layer 9, the command line (`gaitdrake ...`) and the demo. Library code below has no argparse."""
