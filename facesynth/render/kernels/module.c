/* The module facesynth.render._kernels: facesynth's optional C kernels, one source each (see kernels.h),
 * registered here. Only facesynth.render.native imports it; facesynth falls back to numpy/OpenCV
 * when it is not built (setup.py builds it where a C compiler is found).
 */
#include "kernels.h"

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "facesynth.render._kernels",
    "facesynth's optional C kernels (fused cubic sampling, pose refinement, soft symmetry, input preparation); "
    "see facesynth.render.native.", -1, NULL,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    PyObject *mod = PyModule_Create(&module);
    if (mod != NULL && (fs_add_sampling(mod) < 0 || fs_add_pose(mod) < 0 || fs_add_symmetry(mod) < 0 ||
                        fs_add_border_mask(mod) < 0 || fs_add_smooth_pad(mod) < 0)) {
        Py_DECREF(mod);
        return NULL;
    }
    return mod;
}
