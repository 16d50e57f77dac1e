#include "opspace/io.hpp"

#include <arpa/inet.h>
#include <errno.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <stdexcept>

namespace opspace {

namespace {

constexpr uint32_t CAN_EFF_FLAG = 0x80000000u, CAN_RTR_FLAG = 0x40000000u, CAN_ERR_FLAG = 0x20000000u;
constexpr uint32_t CAN_EFF_MASK = 0x1FFFFFFFu;
constexpr uint8_t CANFD_BRS = 0x01, CANFD_FDF = 0x04;
constexpr uint32_t BURST_MAGIC = 0xFFFFFFFFu;
constexpr int MAX_BURST = 16;
constexpr size_t CAN_MTU = 16, CANFD_MTU = 72, BURST_HEADER = 8;

double to_s(const timespec& ts) { return static_cast<double>(ts.tv_sec) + static_cast<double>(ts.tv_nsec) * 1e-9; }

// SocketCAN's can_frame / canfd_frame layout (the udp_loopback datagram of one frame)
size_t pack(const CanFrame& f, uint8_t* out) {
  uint32_t id = f.id & (f.extended ? CAN_EFF_MASK : 0x7FFu);
  if (f.extended) id |= CAN_EFF_FLAG;
  if (f.remote) id |= CAN_RTR_FLAG;
  if (f.error) id |= CAN_ERR_FLAG;
  const size_t size = f.fd ? CANFD_MTU : CAN_MTU;
  std::memset(out, 0, size);
  std::memcpy(out, &id, 4);  // little endian (x86-64, as SocketCAN's host order)
  out[4] = f.len;
  if (f.fd) out[5] = static_cast<uint8_t>(CANFD_FDF | (f.brs ? CANFD_BRS : 0));
  std::memcpy(out + 8, f.data, f.len);
  return size;
}

bool unpack(const uint8_t* p, bool fd, CanFrame& f) {
  uint32_t id;
  std::memcpy(&id, p, 4);
  const uint8_t len = p[4];
  if (len > (fd ? 64 : 8)) return false;
  f = CanFrame{};
  f.extended = id & CAN_EFF_FLAG;
  f.remote = id & CAN_RTR_FLAG;
  f.error = id & CAN_ERR_FLAG;
  f.id = id & (f.extended ? CAN_EFF_MASK : 0x7FFu);
  f.len = len;
  f.fd = fd;
  f.brs = fd && (p[5] & CANFD_BRS);
  if (!f.remote) std::memcpy(f.data, p + 8, len);
  return true;
}

}  // namespace

double monotonic_s() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return to_s(ts);
}

double wall_s() {
  timespec ts;
  clock_gettime(CLOCK_REALTIME, &ts);
  return to_s(ts);
}

double thread_cpu_s() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return to_s(ts);
}

void sleep_until(double t) {
  timespec ts;
  ts.tv_sec = static_cast<time_t>(std::floor(t));
  ts.tv_nsec = static_cast<long>((t - std::floor(t)) * 1e9);
  if (ts.tv_nsec >= 1000000000L) {
    ts.tv_sec += 1;
    ts.tv_nsec -= 1000000000L;
  }
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, nullptr) == EINTR) {
  }
}

FdBus::FdBus(const FdBusConfig& cfg) : cfg_(cfg) {
  event_fd_ = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
  if (event_fd_ < 0) throw std::runtime_error(std::string("eventfd: ") + std::strerror(errno));
  if (cfg_.kind == FdBusConfig::UDP_LOOPBACK) {
    in_addr a{};
    if (inet_pton(AF_INET, cfg_.dest_group.c_str(), &a) != 1)
      throw std::invalid_argument("udp_loopback: bad group " + cfg_.dest_group);
    dest_ip_ = a.s_addr;
  }
  if (!cfg_.accept.empty() && cfg_.accept.size() != 2048) throw std::invalid_argument("acceptance table: 2048 entries");
  for (int i = 0; i < READ_BATCH; ++i) {
    iov_[i] = iovec{bufs_[i], sizeof bufs_[i]};
    msgs_[i] = mmsghdr{};
    msgs_[i].msg_hdr.msg_iov = &iov_[i];
    msgs_[i].msg_hdr.msg_iovlen = 1;
    msgs_[i].msg_hdr.msg_control = control_[i];
    if (cfg_.kind == FdBusConfig::UDP_LOOPBACK) msgs_[i].msg_hdr.msg_name = &src_[i];
  }
  if (cfg_.kind == FdBusConfig::UDP_LOOPBACK) {  // a sender connected to the group needs no address
    sockaddr_in peer{};
    socklen_t len = sizeof peer;
    tx_connected_ = getpeername(cfg_.tx_fd, reinterpret_cast<sockaddr*>(&peer), &len) == 0 &&
                    peer.sin_addr.s_addr == dest_ip_ && ntohs(peer.sin_port) == cfg_.dest_port;
  }
}

FdBus::~FdBus() {
  if (event_fd_ >= 0) close(event_fd_);
}

void FdBus::wake() {
  const uint64_t one = 1;
  ssize_t r = write(event_fd_, &one, sizeof one);
  (void)r;
}

bool FdBus::accepted(const CanFrame& f) const {
  if (cfg_.accept.empty()) return true;
  if (f.extended || f.id >= 0x800) return false;  // our nodes consume standard ids only
  return cfg_.accept[f.id] != 0;
}

// what waits in the socket (up to READ_BATCH datagrams or frames, one system call) into pending_;
// false: nothing was there
bool FdBus::read_some(double stamp_fallback) {
  const bool udp = cfg_.kind == FdBusConfig::UDP_LOOPBACK;
  for (int i = 0; i < READ_BATCH; ++i) {  // what the last call changed
    msgs_[i].msg_hdr.msg_controllen = sizeof control_[i];
    msgs_[i].msg_hdr.msg_namelen = udp ? sizeof src_[i] : 0;
  }
  const int got = recvmmsg(cfg_.rx_fd, msgs_, READ_BATCH, MSG_DONTWAIT, nullptr);
  if (got <= 0) return false;
  for (int i = 0; i < got; ++i) {
    msghdr& msg = msgs_[i].msg_hdr;
    double stamp = 0.0;
    for (cmsghdr* c = CMSG_FIRSTHDR(&msg); c; c = CMSG_NXTHDR(&msg, c)) {
      if (c->cmsg_level != SOL_SOCKET) continue;
      if (c->cmsg_type == SO_TIMESTAMPNS) {
        timespec ts;
        std::memcpy(&ts, CMSG_DATA(c), sizeof ts);
        stamp = to_s(ts);
      } else if (c->cmsg_type == SO_RXQ_OVFL) {
        uint32_t dropped;
        std::memcpy(&dropped, CMSG_DATA(c), sizeof dropped);
        rx_dropped = dropped;
      }
    }
    if (udp && cfg_.drop_own && ntohs(src_[i].sin_port) == cfg_.own_port) continue;  // our own echo
    take_datagram(bufs_[i], msgs_[i].msg_len, stamp == 0.0 ? stamp_fallback : stamp);
  }
  return true;
}

void FdBus::take_datagram(const uint8_t* buf, size_t n, double stamp) {
  uint32_t first = 0;
  if (n >= 4) std::memcpy(&first, buf, 4);
  CanFrame frames[MAX_BURST];
  int count = 0;
  if (cfg_.kind == FdBusConfig::UDP_LOOPBACK && n >= 4 && first == BURST_MAGIC) {
    if (n < BURST_HEADER) {
      ++rx_invalid;
      return;
    }
    uint16_t declared;
    std::memcpy(&declared, buf + 4, 2);
    const uint8_t kind = buf[6];
    const size_t layout = kind == 1 ? CANFD_MTU : CAN_MTU;
    if (kind > 1 || declared < 1 || declared > MAX_BURST || n != BURST_HEADER + declared * layout) {
      ++rx_invalid;
      return;
    }
    for (int i = 0; i < declared; ++i) {
      if (!unpack(buf + BURST_HEADER + i * layout, kind == 1, frames[i])) {
        ++rx_invalid;
        return;
      }
    }
    count = declared;
  } else if (n == CAN_MTU || n == CANFD_MTU) {
    if (!unpack(buf, n == CANFD_MTU, frames[0])) {
      ++rx_invalid;
      return;
    }
    count = 1;
  } else {
    ++rx_invalid;
    return;
  }
  if (frames[0].fd && !cfg_.fd) return;  // a classic bus drops FD frames
  for (int i = 0; i < count; ++i) {
    if (!accepted(frames[i])) continue;
    frames[i].t_wall = stamp;
    pending_.push_back(frames[i]);
  }
}

bool FdBus::recv(CanFrame& out, double timeout_s) {
  if (!pending_.empty() || read_some(wall_s())) {  // what is there first (filtered datagrams included)
    if (take_pending(out)) return true;
  }
  const double deadline = timeout_s >= 0 ? monotonic_s() + timeout_s : 0.0;
  for (;;) {
    timespec ts{};
    const timespec* tsp = nullptr;
    if (timeout_s >= 0) {
      const double left = deadline - monotonic_s();
      if (left <= 0) return false;
      ts.tv_sec = static_cast<time_t>(left);
      ts.tv_nsec = static_cast<long>((left - static_cast<double>(ts.tv_sec)) * 1e9);
      tsp = &ts;
    }
    pollfd fds[3] = {{cfg_.rx_fd, POLLIN, 0}, {event_fd_, POLLIN, 0}, {cfg_.note_fd, POLLIN, 0}};
    const int r = ppoll(fds, cfg_.note_fd >= 0 ? 3 : 2, tsp, nullptr);
    if (r < 0 && errno != EINTR) throw std::runtime_error(std::string("poll: ") + std::strerror(errno));
    if (r == 0) return false;  // the timeout: nothing came
    if (r > 0 && (fds[1].revents & POLLIN)) {
      uint64_t v;
      ssize_t k = read(event_fd_, &v, sizeof v);
      (void)k;
      return false;
    }
    if (r > 0 && cfg_.note_fd >= 0 && (fds[2].revents & POLLIN)) {
      read_notes();
      if (!notes_.empty()) return false;
    }
    if (read_some(wall_s()) && take_pending(out)) return true;
  }
}

void FdBus::read_notes() {
  uint8_t buf[64];
  for (;;) {
    const ssize_t k = ::recv(cfg_.note_fd, buf, sizeof buf, MSG_DONTWAIT);
    if (k < 0) return;  // EAGAIN: none left (or an error the next look sees again)
    AnswerNote n;
    if (decode_answer_note(buf, static_cast<int>(k), n)) notes_.push_back(n);  // else not a note: ignored
  }
}

bool FdBus::take_note(AnswerNote& out) {
  if (cfg_.note_fd < 0) return false;
  if (notes_.empty()) read_notes();
  if (notes_.empty()) return false;
  out = notes_.front();
  notes_.pop_front();
  return true;
}

bool FdBus::wait_note(double timeout_s) {
  if (cfg_.note_fd < 0) return false;
  if (notes_.empty()) read_notes();
  const double deadline = monotonic_s() + timeout_s;
  while (notes_.empty()) {
    const double left = deadline - monotonic_s();
    if (left <= 0) return false;
    timespec ts{static_cast<time_t>(left), static_cast<long>((left - std::floor(left)) * 1e9)};
    pollfd fds[2] = {{cfg_.note_fd, POLLIN, 0}, {event_fd_, POLLIN, 0}};
    const int r = ppoll(fds, 2, &ts, nullptr);
    if (r < 0 && errno != EINTR) throw std::runtime_error(std::string("poll: ") + std::strerror(errno));
    if (r > 0 && (fds[1].revents & POLLIN)) {
      uint64_t v;
      ssize_t k = read(event_fd_, &v, sizeof v);
      (void)k;
      return false;
    }
    read_notes();
  }
  return true;
}

bool send_answer_note(int fd, const AnswerNote& note) {
  uint8_t buf[ANSWER_NOTE_BYTES];
  encode_answer_note(buf, note);
  return ::send(fd, buf, sizeof buf, 0) == static_cast<ssize_t>(sizeof buf);
}

bool FdBus::take_pending(CanFrame& out) {
  // a datagram may bring nothing for us (our own echo, filtered ids): then pending_ stays empty
  while (pending_.empty()) {
    if (!read_some(wall_s())) return false;
  }
  out = pending_.front();
  pending_.pop_front();
  return true;
}

int FdBus::send(const CanFrame* frames, int n) {
  int sent = 0;
  if (cfg_.kind == FdBusConfig::SOCKETCAN) {
    for (int i = 0; i < n; ++i) {
      uint8_t buf[CANFD_MTU];
      const size_t size = pack(frames[i], buf);
      if (::send(cfg_.tx_fd, buf, size, MSG_DONTWAIT) == static_cast<ssize_t>(size)) {
        ++sent;
      } else {
        ++send_errors;
      }
    }
    return sent;
  }
  sockaddr_in dest{};
  dest.sin_family = AF_INET;
  dest.sin_port = htons(static_cast<uint16_t>(cfg_.dest_port));
  dest.sin_addr.s_addr = dest_ip_;
  int i = 0;
  while (i < n) {
    int j = i + 1;
    while (j < n && j - i < MAX_BURST && frames[j].fd == frames[i].fd) ++j;
    uint8_t buf[BURST_HEADER + MAX_BURST * CANFD_MTU];
    size_t size = 0;
    if (j - i > 1) {
      const uint32_t magic = BURST_MAGIC;
      const uint16_t count = static_cast<uint16_t>(j - i);
      std::memcpy(buf, &magic, 4);
      std::memcpy(buf + 4, &count, 2);
      buf[6] = frames[i].fd ? 1 : 0;
      buf[7] = 0;
      size = BURST_HEADER;
      for (int k = i; k < j; ++k) size += pack(frames[k], buf + size);
    } else {
      size = pack(frames[i], buf);
    }
    const ssize_t wrote = tx_connected_ ? ::send(cfg_.tx_fd, buf, size, MSG_DONTWAIT)
                                        : sendto(cfg_.tx_fd, buf, size, MSG_DONTWAIT,
                                                 reinterpret_cast<const sockaddr*>(&dest), sizeof dest);
    if (wrote == static_cast<ssize_t>(size)) {
      sent += j - i;
    } else {
      send_errors += j - i;
    }
    i = j;
  }
  return sent;
}

}  // namespace opspace
