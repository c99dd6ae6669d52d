// The one Python module of lapclip's native kernels: each file binds its own functions.

#include <pybind11/pybind11.h>

void bind_cloud_kernels(pybind11::module_& m);
void bind_geometry_kernels(pybind11::module_& m);
void bind_ptnet_kernels(pybind11::module_& m);
void bind_rcm_kernels(pybind11::module_& m);
void bind_tracker_kernels(pybind11::module_& m);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  bind_cloud_kernels(m);
  bind_geometry_kernels(m);
  bind_ptnet_kernels(m);
  bind_rcm_kernels(m);
  bind_tracker_kernels(m);
}
