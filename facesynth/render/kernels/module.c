/* The module facesynth.render._kernels: facesynth's optional C kernels, one source each (see
 * kernels.h), registered here. Only facesynth.render.native imports it; facesynth falls back to numpy/OpenCV
 * when it is not built (setup.py builds it where a C compiler is found).
 */
#include "kernels.h"

#define FS_METHOD(name) {#name, name, METH_VARARGS, name##_doc}
static PyMethodDef methods[] = {
    FS_METHOD(cubic),  FS_METHOD(refine_pose), FS_METHOD(symmetry_weights), FS_METHOD(mirror_blend),
    FS_METHOD(black_border_mask), FS_METHOD(smooth_pad), FS_METHOD(shrink_area), FS_METHOD(depth_splat),
    FS_METHOD(reflect_offsets), FS_METHOD(occlusion_lookup), FS_METHOD(crown_move), FS_METHOD(row_smooth),
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "facesynth.render._kernels",
    "facesynth's optional C kernels (fused cubic sampling, pose refinement, soft symmetry, input preparation, "
    "occlusion fill, the crown's layout, stretched rows); "
    "see facesynth.render.native.", -1, methods,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && (PyModule_AddIntConstant(mod, "AVAILABLE", fs_sampling_isa() > 0) < 0 ||
                        PyModule_AddIntConstant(mod, "ISA_LEVEL", fs_sampling_isa()) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
