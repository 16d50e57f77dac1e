// The opspace_core extension module: each part binds itself (bind_*.cpp, built in parallel).
#include <nanobind/nanobind.h>

namespace nb = nanobind;

void bind_model(nb::module_& m);
void bind_plant(nb::module_& m);
void bind_servo(nb::module_& m);
void bind_master(nb::module_& m);

NB_MODULE(opspace_core, m) {
  nb::set_leak_warnings(false);  // objects alive at exit (gc.freeze keeps them) are not leaks
  m.doc() = "opspace-hil's compiled core: the coefficient set, the emulator's SYNC path, the servo's cycle";
  bind_model(m);
  bind_plant(m);
  bind_servo(m);
  bind_master(m);
}
