# Entry-point groups a driver registers under (``drivers.registry``); here, with no imports, so a
# cell config can name them without loading the drivers.
ROBOT_GROUP = "kincell.robot_drivers"
TRACKER_GROUP = "kincell.tracker_drivers"
