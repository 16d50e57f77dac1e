// Frame I/O for the core's threads, on the file descriptors of a bus bus/factory.py opened (the
// python-can bus keeps owning them: buses are opened in one place), and the wall/monotonic clocks.
//
// * socketcan: a raw CAN socket; struct can_frame / canfd_frame, one write per frame.
// * udp_loopback (bus/transport/udp_loopback.py): the same layouts as datagrams to a loopback
//   multicast group, several frames queued at one instant as one burst datagram; our own echo is
//   dropped (in the kernel when the bus attached its filter, else here) and the bus's acceptance
//   table applies to every frame (the kernel checks single frames only).
// Both stamp received frames with the kernel's receive time on the wall clock (SO_TIMESTAMPNS).
#pragma once

#include <netinet/in.h>
#include <sys/socket.h>

#include <cstdint>
#include <deque>
#include <string>
#include <vector>

#include "opspace/can.hpp"

namespace opspace {

double monotonic_s();  // CLOCK_MONOTONIC, as Python's time.monotonic()
double wall_s();       // CLOCK_REALTIME, as time.time()
double thread_cpu_s();
// sleep until the absolute monotonic time (clock_nanosleep, TIMER_ABSTIME); never spins
void sleep_until(double t_monotonic_s);

struct FdBusConfig {
  enum Kind { SOCKETCAN = 0, UDP_LOOPBACK = 1 };
  int kind = SOCKETCAN;
  int rx_fd = -1, tx_fd = -1;  // socketcan: the same socket
  std::string dest_group;      // udp_loopback
  int dest_port = 0;
  int own_port = 0;            // udp_loopback: our sender's port (its echoes are ours)
  bool drop_own = false;       // udp_loopback: the kernel does not drop them
  bool fd = false;             // CAN FD frames allowed (a classic bus drops them)
  std::vector<uint8_t> accept; // 2048 standard ids (empty: every id)
  int note_fd = -1;            // lockstep: a bound datagram socket the emulator's answer notes come to
};

// lockstep: an answer note to the master on a connected datagram socket (can.hpp); false if it failed
bool send_answer_note(int fd, const AnswerNote& note);

class FdBus {
 public:
  explicit FdBus(const FdBusConfig& cfg);
  ~FdBus();
  FdBus(const FdBus&) = delete;
  FdBus& operator=(const FdBus&) = delete;

  // the next frame, waiting up to timeout_s (< 0: without limit); false on timeout or wake(), or
  // when an answer note came (take_note)
  bool recv(CanFrame& out, double timeout_s);
  bool take_note(AnswerNote& out);  // the oldest answer note that came (without waiting)
  bool wait_note(double timeout_s);  // until a note is there to take (no frame is read); false: timeout or wake()
  bool has_notes() const { return cfg_.note_fd >= 0; }
  // frames queued at one instant: one burst datagram where the bus has them
  int send(const CanFrame* frames, int n);  // returns how many went out
  void wake();  // interrupt a blocking recv (any thread)
  int64_t send_errors = 0;
  int64_t rx_invalid = 0;
  int64_t rx_dropped = 0;  // the kernel's count (SO_RXQ_OVFL)

 private:
  static constexpr int READ_BATCH = 16;                    // datagrams per system call
  static constexpr size_t DATAGRAM_MAX = 8 + 16 * 72 + 1;  // a burst of 16 FD frames, and one byte to tell longer ones
  FdBusConfig cfg_;
  int event_fd_ = -1;
  std::deque<CanFrame> pending_;
  std::deque<AnswerNote> notes_;
  uint32_t dest_ip_ = 0;
  bool tx_connected_ = false;
  uint8_t bufs_[READ_BATCH][DATAGRAM_MAX];
  alignas(cmsghdr) uint8_t control_[READ_BATCH][128];
  sockaddr_in src_[READ_BATCH];
  iovec iov_[READ_BATCH];
  mmsghdr msgs_[READ_BATCH];
  bool take_pending(CanFrame& out);
  void read_notes();
  bool read_some(double stamp_fallback);
  void take_datagram(const uint8_t* buf, size_t n, double stamp);
  bool accepted(const CanFrame& f) const;
};

}  // namespace opspace
