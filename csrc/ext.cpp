// torch_flatten._C: registers the fused kernels as torch.ops.torch_flatten_C.*.
//
// The schemas live here; the CPU implementations in <op>/<op>_cpu.cpp and the CUDA ones
// in <op>/<op>.cu (compiled when built WITH_CUDA).  torch_flatten/ops.py wraps them in the
// Python custom ops torch.ops.torch_flatten.* (fake tensors, autograd, reference fallback).
// Importing the module (an empty Python module, see PyInit__C) runs the registrations.
// Method operators only (no ATen/Functions.h): keeps the compile light.
#define TORCH_ASSERT_ONLY_METHOD_OPERATORS
#include <Python.h>
#include <torch/library.h>

#include "flip_free_step/flip_free_step.h"
#include "sd_density/sd_density.h"
#include "sd_hessian_vector/sd_hessian_vector.h"

namespace torch_flatten {
namespace {

bool cuda_built() {
#ifdef WITH_CUDA
  return true;
#else
  return false;
#endif
}

}  // namespace
}  // namespace torch_flatten

TORCH_LIBRARY(torch_flatten_C, m) {
  m.def("sd_density(Tensor verts, Tensor tets, Tensor rest_inv) -> Tensor");
  m.def("sd_density_backward(Tensor grad_density, Tensor verts, Tensor tets, "
        "Tensor rest_inv) -> Tensor");
  m.def("sd_energy(Tensor verts, Tensor tets, Tensor rest_inv, Tensor weights) -> Tensor");
  m.def("sd_energy_and_grad(Tensor verts, Tensor tets, Tensor rest_inv, Tensor weights) "
        "-> (Tensor, Tensor)");
  m.def("flip_free_step(Tensor verts, Tensor direction, Tensor tets) -> Tensor");
  m.def("sd_hessian_vector(Tensor v, Tensor tets, Tensor u, Tensor rv, Tensor lam_sym, "
        "Tensor lam_anti) -> Tensor");
  m.def("cuda_built() -> bool", &torch_flatten::cuda_built);
}

TORCH_LIBRARY_IMPL(torch_flatten_C, CPU, m) {
  m.impl("sd_density", &torch_flatten::sd_density);
  m.impl("sd_density_backward", &torch_flatten::sd_density_backward);
  m.impl("sd_energy", &torch_flatten::sd_energy);
  m.impl("sd_energy_and_grad", &torch_flatten::sd_energy_and_grad);
  m.impl("flip_free_step", &torch_flatten::flip_free_step);
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector);
}

#ifdef WITH_CUDA
TORCH_LIBRARY_IMPL(torch_flatten_C, CUDA, m) {
  m.impl("sd_density", &torch_flatten::sd_density);
  m.impl("sd_density_backward", &torch_flatten::sd_density_backward);
  m.impl("sd_energy", &torch_flatten::sd_energy);
  m.impl("sd_energy_and_grad", &torch_flatten::sd_energy_and_grad);
  m.impl("flip_free_step", &torch_flatten::flip_free_step);
  m.impl("sd_hessian_vector", &torch_flatten::sd_hessian_vector);
}
#endif

extern "C" {
// `import torch_flatten._C` needs a module init; the module itself is empty (the ops are
// reached through torch.ops.torch_flatten_C), as in pytorch/extension-cpp.
PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {
      PyModuleDef_HEAD_INIT, "_C", "torch_flatten fused kernels (see torch.ops.torch_flatten_C)",
      -1, nullptr};
  return PyModule_Create(&module_def);
}
}
