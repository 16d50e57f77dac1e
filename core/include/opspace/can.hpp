// CAN frames, CANopen COB-IDs and the codecs of the cyclic frames, as bus/ids.py and bus/codec.py
// define them (the DBC, bus/opspace.dbc, is the definition). The tests put the core's frames
// through Python's codecs and Python's through the core's (tests/test_plant_core.py frame for frame
// against the Python emulator, tests/test_cyclic_master.py the master against bus.codec frames).
//
// Decoders check the length and return false for a frame of the wrong size; encoders saturate
// integers to the signal's range (Python rounds half to even, as here: std::nearbyint).
#pragma once

#include <cmath>
#include <cstdint>
#include <cstring>

namespace opspace {

struct CanFrame {
  uint32_t id = 0;
  uint8_t len = 0;
  bool fd = false;
  bool brs = false;
  bool extended = false;
  bool remote = false;
  bool error = false;
  double t_wall = 0.0;  // receive time on the host's wall clock (kernel stamp), 0 if none
  uint8_t data[64] = {};
};

namespace ids {
constexpr uint32_t NMT = 0x000, SYNC = 0x080, EMCY = 0x080, TPDO1 = 0x180, RPDO1 = 0x200, TPDO2 = 0x280,
                   RPDO2 = 0x300, SDO_TX = 0x580, SDO_RX = 0x600, HEARTBEAT = 0x700;
constexpr uint32_t FUNCTION_MASK = 0x780, NODE_MASK = 0x07F;
constexpr int MASTER_NODE = 127;
// the node layout (bus/ids.py's): drive j on node j + 1, the F/T sensor on the node after the
// last drive (7 for a six-joint arm)
inline int ft_node(int n_drives) { return n_drives + 1; }
}  // namespace ids

namespace nmt {
constexpr int START = 0x01, STOP = 0x02, ENTER_PRE_OPERATIONAL = 0x80, RESET_NODE = 0x81, RESET_COMMUNICATION = 0x82;
enum State : uint8_t { BOOTUP = 0x00, STOPPED = 0x04, OPERATIONAL = 0x05, PRE_OPERATIONAL = 0x7F };
}  // namespace nmt

namespace ft {
constexpr int COUNTS_PER_N = 50, COUNTS_PER_NM = 1000;  // the DBC's scale factors
constexpr int STATUS_SATURATED = 0x0001, STATUS_BIASED = 0x0002, STATUS_FAULT = 0x8000;
constexpr int CMD_REQUEST_SAMPLE = 0x02, CMD_BIAS = 0x04, CMD_CLEAR_BIAS = 0x05;
}  // namespace ft

inline CanFrame make_frame(uint32_t id, const uint8_t* data, int len, bool fd) {
  CanFrame f;
  f.id = id;
  f.len = static_cast<uint8_t>(len);
  f.fd = fd;
  f.brs = fd;
  if (len) std::memcpy(f.data, data, static_cast<size_t>(len));
  return f;
}

// --- little-endian fields -----------------------------------------------------------------------

inline void put_u16(uint8_t* p, uint32_t v) {
  p[0] = static_cast<uint8_t>(v);
  p[1] = static_cast<uint8_t>(v >> 8);
}
inline void put_u32(uint8_t* p, uint32_t v) {
  for (int i = 0; i < 4; ++i) p[i] = static_cast<uint8_t>(v >> (8 * i));
}
inline uint32_t get_u16(const uint8_t* p) { return p[0] | (static_cast<uint32_t>(p[1]) << 8); }
inline int32_t get_i16(const uint8_t* p) { return static_cast<int16_t>(get_u16(p)); }
inline uint32_t get_u32(const uint8_t* p) {
  return p[0] | (static_cast<uint32_t>(p[1]) << 8) | (static_cast<uint32_t>(p[2]) << 16) |
         (static_cast<uint32_t>(p[3]) << 24);
}
inline int32_t get_i32(const uint8_t* p) { return static_cast<int32_t>(get_u32(p)); }

// round half to even (Python's round), saturated to [lo, hi]; ``saturated`` says if it was clipped
inline int64_t saturate_round(double v, int64_t lo, int64_t hi, bool* saturated = nullptr) {
  const double r = std::nearbyint(v);
  bool sat = false;
  int64_t out;
  if (r < static_cast<double>(lo)) {
    out = lo;
    sat = true;
  } else if (r > static_cast<double>(hi)) {
    out = hi;
    sat = true;
  } else {
    out = static_cast<int64_t>(r);
  }
  if (saturated) *saturated = sat;
  return out;
}

// --- the cyclic frames (bus/codec.py) -----------------------------------------------------------

// RPDO1: controlword u16, target torque i16 (per mille of rated)
inline void encode_drive_command(uint8_t* out, int controlword, double torque_permille) {
  put_u16(out, static_cast<uint32_t>(controlword) & 0xFFFF);
  put_u16(out + 2, static_cast<uint32_t>(saturate_round(torque_permille, -32768, 32767)));
}
inline bool decode_drive_command(const CanFrame& f, int& controlword, int& target) {
  if (f.len != 4) return false;
  controlword = static_cast<int>(get_u16(f.data));
  target = get_i16(f.data + 2);
  return true;
}
// TPDO1: statusword u16, position actual i32
inline void encode_drive_feedback(uint8_t* out, int statusword, int64_t position_inc) {
  put_u16(out, static_cast<uint32_t>(statusword) & 0xFFFF);
  put_u32(out + 2, static_cast<uint32_t>(saturate_round(static_cast<double>(position_inc), INT32_MIN, INT32_MAX)));
}
inline bool decode_drive_feedback(const CanFrame& f, int& statusword, int32_t& position) {
  if (f.len != 6) return false;
  statusword = static_cast<int>(get_u16(f.data));
  position = get_i32(f.data + 2);
  return true;
}
// TPDO2: velocity actual i32 (inc/s), torque actual i16 (per mille)
inline void encode_drive_feedback2(uint8_t* out, double velocity_inc_s, double torque_permille) {
  put_u32(out, static_cast<uint32_t>(saturate_round(velocity_inc_s, INT32_MIN, INT32_MAX)));
  put_u16(out + 4, static_cast<uint32_t>(saturate_round(torque_permille, -32768, 32767)));
}
inline bool decode_drive_feedback2(const CanFrame& f, int32_t& velocity, int& torque) {
  if (f.len != 6) return false;
  velocity = get_i32(f.data);
  torque = get_i16(f.data + 4);
  return true;
}
// EMCY: error code u16, error register u8, 5 manufacturer bytes
inline void encode_emergency(uint8_t* out, int code, int reg, const uint8_t manufacturer[5]) {
  put_u16(out, static_cast<uint32_t>(code) & 0xFFFF);
  out[2] = static_cast<uint8_t>(reg);
  std::memcpy(out + 3, manufacturer, 5);
}
inline bool decode_emergency(const CanFrame& f, int& code, int& reg, uint8_t manufacturer[5]) {
  if (f.len != 8) return false;
  code = static_cast<int>(get_u16(f.data));
  reg = f.data[2];
  std::memcpy(manufacturer, f.data + 3, 5);
  return true;
}
inline bool decode_heartbeat(const CanFrame& f, int& state) {
  if (f.len != 1) return false;
  state = f.data[0];
  return true;
}
inline bool decode_nmt(const CanFrame& f, int& command, int& node) {
  if (f.len != 2) return false;
  command = f.data[0];
  node = f.data[1];
  return true;
}
// the F/T sensor's sample: FTS_TPDO1 (Fx, Tx, Fy, Ty counts, i16) and FTS_TPDO2 (Fz, Tz, status, sample)
inline void encode_wrench(uint8_t* a, uint8_t* b, const int counts[6], int status, int sample) {
  put_u16(a, static_cast<uint32_t>(counts[0]));
  put_u16(a + 2, static_cast<uint32_t>(counts[3]));
  put_u16(a + 4, static_cast<uint32_t>(counts[1]));
  put_u16(a + 6, static_cast<uint32_t>(counts[4]));
  put_u16(b, static_cast<uint32_t>(counts[2]));
  put_u16(b + 2, static_cast<uint32_t>(counts[5]));
  put_u16(b + 4, static_cast<uint32_t>(status) & 0xFFFF);
  put_u16(b + 6, static_cast<uint32_t>(sample) & 0xFFFF);
}
inline bool decode_wrench_a(const CanFrame& f, int v[4]) {  // Fx, Tx, Fy, Ty
  if (f.len != 8) return false;
  for (int i = 0; i < 4; ++i) v[i] = get_i16(f.data + 2 * i);
  return true;
}
inline bool decode_wrench_b(const CanFrame& f, int v[4]) {  // Fz, Tz, status, sample
  if (f.len != 8) return false;
  v[0] = get_i16(f.data);
  v[1] = get_i16(f.data + 2);
  v[2] = static_cast<int>(get_u16(f.data + 4));
  v[3] = static_cast<int>(get_u16(f.data + 6));
  return true;
}
inline bool decode_ft_command(const CanFrame& f, int& command) {
  if (f.len != 1) return false;
  command = f.data[0];
  return true;
}

// --- lockstep's answer note (not a CAN frame) -----------------------------------------------------
//
// In lockstep only the emulator knows that a frame of its answer was lost (an injected drop, a
// bus-off), and a master that waits for it cannot tell a lost frame from a slow process. So after
// each SYNC it takes from the wire the emulator says, on a side channel beside the bus (a loopback
// datagram; in one process a call), how many PDOs it sent in answer; the master takes that many
// of this SYNC's and counts what did not come as lost, as a real-time master does at its
// deadline, instead of waiting. It decides on the frames it took, never on when the note came,
// so a run is the same in one process and as processes.
struct AnswerNote {
  int64_t sync = 0;  // the emulator's count of SYNCs on the wire (1: the first)
  // its answer's process data (every TPDO1 and TPDO2: the drives' and the sensor's) that leaves
  // the wire before the next SYNC: a later one (a delay fault) is the next cycle's late frame, as
  // in real time. EMCYs and heartbeats are not counted: they may also come of frames the node
  // takes after the SYNC, which the note cannot wait for.
  int frames = 0;
  static bool counted(const CanFrame& f) {
    const uint32_t base = f.id & ids::FUNCTION_MASK;
    return !f.extended && !f.remote && (base == ids::TPDO1 || base == ids::TPDO2);
  }
  void add(const CanFrame& f, double t_end_s, double next_sync_s) {
    if (counted(f) && t_end_s < next_sync_s) ++frames;
  }
};
constexpr int ANSWER_NOTE_BYTES = 24;
constexpr uint32_t ANSWER_NOTE_MAGIC = 0x4E41504F;  // "OPAN"
inline void encode_answer_note(uint8_t* p, const AnswerNote& n) {
  put_u32(p, ANSWER_NOTE_MAGIC);
  put_u32(p + 4, static_cast<uint32_t>(n.sync & 0xFFFFFFFF));
  put_u32(p + 8, static_cast<uint32_t>(static_cast<uint64_t>(n.sync) >> 32));
  put_u32(p + 12, static_cast<uint32_t>(n.frames));
  put_u32(p + 16, 0);
  put_u32(p + 20, 0);
}
inline bool decode_answer_note(const uint8_t* p, int len, AnswerNote& n) {
  if (len != ANSWER_NOTE_BYTES || get_u32(p) != ANSWER_NOTE_MAGIC) return false;
  n.sync = static_cast<int64_t>(static_cast<uint64_t>(get_u32(p + 4)) | (static_cast<uint64_t>(get_u32(p + 8)) << 32));
  n.frames = static_cast<int>(get_u32(p + 12));
  return true;
}

}  // namespace opspace
