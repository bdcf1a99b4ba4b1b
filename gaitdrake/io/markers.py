"""The model's markers: the names every layer above uses (Plug-in-Gait labels; the skeleton
places each one as an SDF frame on its segment)."""

MARKERS = (
    "LASI", "RASI", "LPSI", "RPSI", "LTHI", "RTHI", "LKNE", "RKNE", "LTIB", "RTIB",
    "LANK", "RANK", "LHEE", "RHEE", "LTOE", "RTOE", "C7", "T10", "CLAV", "STRN",
)
PELVIS_MARKERS = ("LASI", "RASI", "LPSI", "RPSI")  # the markers on the floating base
