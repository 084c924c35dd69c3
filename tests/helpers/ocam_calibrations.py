"""Two OCamCalib calibrations as published: MPI's (jianwang-mpi/SceneEgo utils/fisheye/
fisheye.calibration_05_08.json, principal point in `intrinsic`) and UnrealEgo's
(hiroyasuakada/UnrealEgo utils/fisheye_calibration_UEP.json, `image_center`)."""

MPI = {
    "name": "egosyn", "sensor": [1, 1], "size": [1280, 1024], "animated": 0,
    "intrinsic": [[500, 0, 614.93216999, 0], [0, 500, 527.53465649, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    "imageCircleRadius": 512.0,
    "polynomialC2W": [-2.924126419694919E+02, 0.0, 1.075613595858202E-03, 2.072664555244253E-07,
                      4.493499097653669E-10, -1.192028310212584E-15, -1.822337421183959E-17],
    "polynomialW2C": [4.785893205484341E+02, 3.503715828980770E+02, 7.900065565120241E+01, 6.228794005673283E+01,
                      3.264466851189552E+01, 1.568380500967838E+01, 7.766879336977007E+00, 2.190791369989537E+00,
                      -1.084229689289942E-01, -1.903842667463734E-01, -2.776267870029922E-02],
    "affine": [9.997488697329212E-01, -2.240239372797548E-04, 3.318272123957599E-04],
    "extrinsic": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "radial": 0,
}

UNREALEGO = {
    "name": "unreal_ego_pose", "size": [1024, 1024], "imageCircleRadius": 512,
    "image_center": [511.1183388444314, 510.8730105600536],
    "polynomialC2W": [-516.7691300636768, 0, 0.001827567433476, -0.000009458375642153957, 4.460350926140045e-8,
                      -9.434841474792276e-11, 8.099831344095236e-14],
    "polynomialW2C": [541.084422, 133.996745, -53.833198, 60.96083, -24.78051, 12.451492, -30.240511, 26.90122,
                      116.38499, -133.991117, -141.904687, 184.05592, 107.45616, -125.552875, -55.66342, 44.209519,
                      18.234651, -6.410899, -2.737066],
    "affine": [0.999997845608931, -0.00003641214346960503, -0.0000492182252254407],
}


def ocam(calib):
    """The OCam of a calibration dict, built directly (the JSON reader is tested on its own)."""
    from egopose_pl.camera import OCam

    centre = calib.get("image_center") or [calib["intrinsic"][0][2], calib["intrinsic"][1][2]]
    c2w = calib["polynomialC2W"]
    return OCam(fx=-c2w[0], fy=-c2w[0], cx=centre[0], cy=centre[1], width=calib["size"][0], height=calib["size"][1],
                c2w=tuple(c2w), w2c=tuple(calib["polynomialW2C"]), affine=tuple(calib["affine"]))
