"""The twin's revision, recorded with every evaluation: results of different revisions are not
comparable, so each results page says which revision each cell ran on."""

TWIN_REVISION = 2
TWIN_REVISIONS = {
    1: "until stop 23, PyBullet held every joint to the thumb's 1.64 rad/s",
    2: "the arms reach their published speeds",
}
