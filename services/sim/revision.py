"""The twin's revision, recorded with every evaluation: results of different revisions are not
comparable, so each results page says which revision each cell ran on."""

TWIN_REVISION = 3
TWIN_REVISIONS = {   # what changed, and the date it did
    1: "2026-12-13, the first twin: PyBullet held every joint to the thumb's 1.64 rad/s velocity limit "
       "(the arms at 42 % of their speed)",
    2: "2026-12-21, each arm joint reaches its own published speed limit (3.14 and 3.93 rad/s)",
    3: "2026-12-25, a twin as hard as the real cell: ZED2-like stereo depth and RGB sensor noise, "
       "exposure and white balance; a per-scene head-camera and joint-zero calibration error the "
       "pipeline does not know; three instances per task kind (one held out, the instance split); "
       "per-scene mass, friction and restitution; the light varied in every split (docs/sim.md)",
}

# The twin's head camera and calibration: revision 3 draws both per scene; the first two
# revisions' perfect ones stay selectable (``--sensor ideal --exact-calibration``) to reproduce
# and compare earlier results.
SENSORS = ("zed2", "ideal")          # stereo depth with a ZED2's errors and RGB sensor noise | a perfect render
CALIBRATIONS = ("drawn", "exact")    # per-scene camera-pose and joint-zero errors | none
