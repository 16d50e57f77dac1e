// COEFFICIENTS message bodies (bus/messages.py, the one definition of the message): a coefficient
// set's fields in the schema's order, each row-major as numpy ravels it, float64. The parameter
// level writes its sets with write_body, the servo reads them with read_body; the field names
// come from the schema (Python), so its order is never restated here. The message's own scalars
// (seq, cycle, t_eval_s, eval_time_s) are the caller's: write_body leaves their places as they
// are, read_body skips them. A body that does not fit its fields, or a field a coefficient set
// does not have, is refused (std::invalid_argument, naming it).
#pragma once

#include <cstddef>
#include <string>
#include <vector>

#include "opspace/model.hpp"

namespace opspace {

void write_body(const Coefficients& c, const std::vector<std::string>& fields, double* out, size_t size);

// n: the joints of the message (its header's); dJ all zeros: not evaluated (has_derivatives false)
void read_body(const double* in, size_t size, int n, const std::vector<std::string>& fields, Coefficients& c);

}  // namespace opspace
