//! ROBOTIS Dynamixel Protocol 2.0: packet framing, byte stuffing, CRC-16, the instructions
//! the bridge uses (ping, read, write, sync write, sync read, bulk read) and a status-packet
//! parser. Allocation-free: packets are built in and parsed from fixed buffers.
//!
//! Packet: `FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H`. LEN counts the
//! instruction, the (stuffed) parameters and the CRC. The CRC (poly 0x8005, init 0, not
//! reflected) covers everything from the header to the last parameter. Inside the
//! instruction and parameters, `FF FF FD` is sent as `FF FF FD FD`.

/// Packet header and reserved byte.
pub const HEADER: [u8; 4] = [0xFF, 0xFF, 0xFD, 0x00];
/// The broadcast ID (sync and bulk instructions).
pub const BROADCAST_ID: u8 = 0xFE;
/// Largest packet handled, bytes.
pub const MAX_PACKET: usize = 1024;
/// Most servos in one sync or bulk instruction.
pub const MAX_SERVOS: usize = 32;

/// Instruction codes.
pub mod inst {
    /// Ping.
    pub const PING: u8 = 0x01;
    /// Read from the control table.
    pub const READ: u8 = 0x02;
    /// Write to the control table.
    pub const WRITE: u8 = 0x03;
    /// Reboot.
    pub const REBOOT: u8 = 0x08;
    /// A status packet (a reply).
    pub const STATUS: u8 = 0x55;
    /// Sync read: one address range from several servos.
    pub const SYNC_READ: u8 = 0x82;
    /// Sync write: one address range to several servos.
    pub const SYNC_WRITE: u8 = 0x83;
    /// Bulk read: a range of its own from each servo.
    pub const BULK_READ: u8 = 0x92;
}

/// Control-table addresses and sizes of the X series (XM430, XH540, ...).
pub mod addr {
    /// Return delay time, 1 byte, 2 us per unit.
    pub const RETURN_DELAY_TIME: u16 = 9;
    /// Operating mode, 1 byte (3: position, 4: extended position).
    pub const OPERATING_MODE: u16 = 11;
    /// Torque enable, 1 byte.
    pub const TORQUE_ENABLE: u16 = 64;
    /// Bus Watchdog, 1 byte signed: 0 off (and clears its error), 1-127 on in units of
    /// 20 ms, -1 tripped (the servo stopped; goal values are read-only until 0 is written).
    pub const BUS_WATCHDOG: u16 = 98;
    /// Goal PWM, the first goal value (Goal PWM, Current, Velocity, Position: 100-119).
    pub const GOAL_PWM: u16 = 100;
    /// Hardware error status, 1 byte.
    pub const HARDWARE_ERROR_STATUS: u16 = 70;
    /// Goal position, 4 bytes, signed counts.
    pub const GOAL_POSITION: u16 = 116;
    /// Present current, 2 bytes, signed (about 2.69 mA per unit on the XM430).
    pub const PRESENT_CURRENT: u16 = 126;
    /// Present velocity, 4 bytes.
    pub const PRESENT_VELOCITY: u16 = 128;
    /// Present position, 4 bytes, signed counts.
    pub const PRESENT_POSITION: u16 = 132;
    /// Operating mode value: extended position control (multi-turn).
    pub const MODE_EXTENDED_POSITION: u8 = 4;
}

/// Bits of a status packet's error byte.
pub mod status_error {
    /// Bit 7: a hardware error is latched (read the hardware error status).
    pub const ALERT: u8 = 0x80;
    /// Low 7 bits: the error number (1 result fail, 2 instruction, 3 CRC, 4 data range,
    /// 5 data length, 6 data limit, 7 access).
    pub const NUMBER: u8 = 0x7F;
}

const CRC: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_UMTS);

/// The protocol's CRC-16 of `bytes`.
pub fn crc16(bytes: &[u8]) -> u16 {
    CRC.checksum(bytes)
}

/// A packet being built or received.
#[derive(Clone)]
pub struct Packet {
    buf: [u8; MAX_PACKET],
    len: usize,
}

impl Default for Packet {
    fn default() -> Self {
        Self { buf: [0; MAX_PACKET], len: 0 }
    }
}

impl std::fmt::Debug for Packet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Packet({:02X?})", self.bytes())
    }
}

/// Why a packet could not be built or parsed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PacketError {
    /// The packet would exceed [`MAX_PACKET`].
    TooLong,
    /// The CRC does not match.
    BadCrc,
    /// The length field is shorter than a status packet.
    BadLength,
    /// The bytes ended inside a packet.
    Short,
    /// A reply came from another servo than the one expected.
    WrongId,
    /// A reply is not a status packet, or carries fewer parameters than asked for.
    Malformed,
}

impl std::fmt::Display for PacketError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::TooLong => "packet too long",
            Self::BadCrc => "wrong CRC",
            Self::BadLength => "bad length field",
            Self::Short => "short frame",
            Self::WrongId => "reply from another ID",
            Self::Malformed => "malformed status packet",
        })
    }
}

impl Packet {
    /// The packet's bytes.
    pub fn bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }

    /// Starts a packet to `id` with instruction `inst`; parameters follow with
    /// [`Packet::param`] and the packet ends with [`Packet::finish`].
    pub fn start(&mut self, id: u8, inst: u8) {
        self.buf[..4].copy_from_slice(&HEADER);
        self.buf[4] = id;
        self.buf[7] = inst;
        self.len = 8;
    }

    /// Appends parameter bytes, stuffing as it goes.
    pub fn param(&mut self, bytes: &[u8]) -> Result<(), PacketError> {
        for &b in bytes {
            if self.len + 3 > MAX_PACKET {
                return Err(PacketError::TooLong);
            }
            self.buf[self.len] = b;
            self.len += 1;
            // FF FF FD inside the instruction and parameters gets an extra FD.
            if b == 0xFD && self.len >= 10 && self.buf[self.len - 3] == 0xFF && self.buf[self.len - 2] == 0xFF {
                self.buf[self.len] = 0xFD;
                self.len += 1;
            }
        }
        Ok(())
    }

    /// Writes the length and the CRC.
    pub fn finish(&mut self) -> Result<(), PacketError> {
        if self.len + 2 > MAX_PACKET {
            return Err(PacketError::TooLong);
        }
        let length = (self.len - 7 + 2) as u16;
        self.buf[5..7].copy_from_slice(&length.to_le_bytes());
        let crc = crc16(&self.buf[..self.len]);
        self.buf[self.len..self.len + 2].copy_from_slice(&crc.to_le_bytes());
        self.len += 2;
        Ok(())
    }

    /// A ping.
    pub fn ping(&mut self, id: u8) -> &Self {
        self.start(id, inst::PING);
        self.finish().expect("a ping fits");
        self
    }

    /// A read of `len` bytes at `address`.
    pub fn read(&mut self, id: u8, address: u16, len: u16) -> &Self {
        self.start(id, inst::READ);
        self.param(&address.to_le_bytes()).expect("fits");
        self.param(&len.to_le_bytes()).expect("fits");
        self.finish().expect("a read fits");
        self
    }

    /// A write of `data` at `address`.
    pub fn write(&mut self, id: u8, address: u16, data: &[u8]) -> Result<&Self, PacketError> {
        self.start(id, inst::WRITE);
        self.param(&address.to_le_bytes())?;
        self.param(data)?;
        self.finish()?;
        Ok(self)
    }

    /// A sync write of 4-byte signed values (e.g. goal positions) at `address`.
    pub fn sync_write_i32(&mut self, address: u16, ids: &[u8], values: &[i32]) -> Result<&Self, PacketError> {
        self.start(BROADCAST_ID, inst::SYNC_WRITE);
        self.param(&address.to_le_bytes())?;
        self.param(&4u16.to_le_bytes())?;
        for (id, v) in ids.iter().zip(values) {
            self.param(&[*id])?;
            self.param(&v.to_le_bytes())?;
        }
        self.finish()?;
        Ok(self)
    }

    /// A sync write of one byte, the same `value` to each of `ids`, at `address`.
    pub fn sync_write_u8(&mut self, address: u16, ids: &[u8], value: u8) -> Result<&Self, PacketError> {
        self.start(BROADCAST_ID, inst::SYNC_WRITE);
        self.param(&address.to_le_bytes())?;
        self.param(&1u16.to_le_bytes())?;
        for id in ids {
            self.param(&[*id, value])?;
        }
        self.finish()?;
        Ok(self)
    }

    /// A sync read of `len` bytes at `address` from each of `ids` (they answer in order).
    pub fn sync_read(&mut self, address: u16, len: u16, ids: &[u8]) -> Result<&Self, PacketError> {
        self.start(BROADCAST_ID, inst::SYNC_READ);
        self.param(&address.to_le_bytes())?;
        self.param(&len.to_le_bytes())?;
        self.param(ids)?;
        self.finish()?;
        Ok(self)
    }

    /// A bulk read: `(id, address, len)` per servo (they answer in order).
    pub fn bulk_read(&mut self, items: &[(u8, u16, u16)]) -> Result<&Self, PacketError> {
        self.start(BROADCAST_ID, inst::BULK_READ);
        for (id, address, len) in items {
            self.param(&[*id])?;
            self.param(&address.to_le_bytes())?;
            self.param(&len.to_le_bytes())?;
        }
        self.finish()?;
        Ok(self)
    }

    /// A status packet (what a servo sends back).
    pub fn status(&mut self, id: u8, error: u8, params: &[u8]) -> Result<&Self, PacketError> {
        self.start(id, inst::STATUS);
        self.param(&[error])?;
        self.param(params)?;
        self.finish()?;
        Ok(self)
    }
}

/// A received packet, unstuffed: its ID, instruction and parameters (for a status packet
/// the first parameter is the error byte).
#[derive(Clone)]
pub struct Received {
    /// Sender (status) or addressee (instruction).
    pub id: u8,
    /// Instruction code.
    pub inst: u8,
    params: [u8; MAX_PACKET],
    len: usize,
}

impl std::fmt::Debug for Received {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Received(id {}, inst {:#04x}, {:02X?})", self.id, self.inst, self.params())
    }
}

impl Default for Received {
    fn default() -> Self {
        Self { id: 0, inst: 0, params: [0; MAX_PACKET], len: 0 }
    }
}

impl Received {
    /// Parameters (unstuffed).
    pub fn params(&self) -> &[u8] {
        &self.params[..self.len]
    }

    /// A status packet's error byte.
    pub fn error(&self) -> u8 {
        if self.len > 0 {
            self.params[0]
        } else {
            0
        }
    }

    /// A status packet's data (after the error byte).
    pub fn data(&self) -> &[u8] {
        if self.len > 0 {
            &self.params[1..self.len]
        } else {
            &[]
        }
    }
}

/// Finds packets in a byte stream: feed bytes as they come; a complete packet is returned
/// once its CRC is checked. Bytes before a header are skipped (noise, echo).
pub struct Parser {
    buf: [u8; MAX_PACKET],
    len: usize,
}

impl Default for Parser {
    fn default() -> Self {
        Self { buf: [0; MAX_PACKET], len: 0 }
    }
}

impl Parser {
    /// Forgets a partial packet.
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Whether a packet has begun and not ended.
    pub fn in_packet(&self) -> bool {
        self.len > 0
    }

    /// Feeds one byte; returns a packet when it completes one (`Err` for a complete frame
    /// with a wrong CRC or a bad length).
    pub fn push(&mut self, b: u8, out: &mut Received) -> Option<Result<(), PacketError>> {
        // Synchronise on the header.
        if self.len < 4 {
            if b == HEADER[self.len] {
                self.buf[self.len] = b;
                self.len += 1;
            } else {
                self.len = usize::from(b == HEADER[0]);
                if self.len == 1 {
                    self.buf[0] = b;
                }
            }
            return None;
        }
        self.buf[self.len] = b;
        self.len += 1;
        if self.len < 7 {
            return None;
        }
        let length = u16::from_le_bytes([self.buf[5], self.buf[6]]) as usize;
        if length < 3 || 7 + length > MAX_PACKET {
            self.len = 0;
            return Some(Err(PacketError::BadLength));
        }
        if self.len < 7 + length {
            return None;
        }
        let n = self.len;
        self.len = 0;
        let crc = u16::from_le_bytes([self.buf[n - 2], self.buf[n - 1]]);
        if crc16(&self.buf[..n - 2]) != crc {
            return Some(Err(PacketError::BadCrc));
        }
        out.id = self.buf[4];
        out.inst = self.buf[7];
        // Unstuff the parameters.
        let mut k = 0;
        let mut i = 8;
        while i < n - 2 {
            let b = self.buf[i];
            out.params[k] = b;
            k += 1;
            if b == 0xFD
                && i >= 10
                && self.buf[i - 1] == 0xFF
                && self.buf[i - 2] == 0xFF
                && i + 1 < n - 2
                && self.buf[i + 1] == 0xFD
            {
                i += 1; // the stuffed FD
            }
            i += 1;
        }
        out.len = k;
        Some(Ok(()))
    }
}

/// Bytes on the wire of a sync write of `servos` values of `data_len` bytes each.
pub fn sync_write_bytes(servos: usize, data_len: usize) -> usize {
    // header 4, id 1, length 2, instruction 1, address 2, data length 2, CRC 2.
    14 + servos * (1 + data_len)
}

/// Bytes on the wire of a sync read instruction to `servos` servos.
pub fn sync_read_bytes(servos: usize) -> usize {
    14 + servos
}

/// Bytes on the wire of a read instruction to one servo.
pub fn read_bytes() -> usize {
    // header 4, id 1, length 2, instruction 1, address 2, data length 2, CRC 2.
    14
}

/// Bytes on the wire of one status packet carrying `data_len` bytes.
pub fn status_bytes(data_len: usize) -> usize {
    // header 4, id 1, length 2, instruction 1, error 1, CRC 2.
    11 + data_len
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        s.split_whitespace().map(|b| u8::from_str_radix(b, 16).unwrap()).collect()
    }

    // Expected bytes are the worked examples of the ROBOTIS e-Manual, Protocol 2.0.
    #[test]
    fn instruction_packets_match_the_protocol_examples() {
        let mut p = Packet::default();
        assert_eq!(p.ping(1).bytes(), hex("FF FF FD 00 01 03 00 01 19 4E"));
        assert_eq!(p.ping(BROADCAST_ID).bytes(), hex("FF FF FD 00 FE 03 00 01 31 42"));
        assert_eq!(p.read(1, addr::PRESENT_POSITION, 4).bytes(), hex("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15"));
        assert_eq!(
            p.write(1, addr::GOAL_POSITION, &512u32.to_le_bytes()).unwrap().bytes(),
            hex("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89")
        );
        assert_eq!(
            p.sync_read(addr::PRESENT_POSITION, 4, &[1, 2]).unwrap().bytes(),
            hex("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA")
        );
        assert_eq!(
            p.sync_write_i32(addr::GOAL_POSITION, &[1, 2], &[150, 170]).unwrap().bytes(),
            hex("FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87")
        );
    }

    #[test]
    fn status_packets_match_the_protocol_examples() {
        let mut p = Packet::default();
        assert_eq!(
            p.status(1, 0, &[0x06, 0x04, 0x26]).unwrap().bytes(),
            hex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
        );
        assert_eq!(p.status(1, 0, &[]).unwrap().bytes(), hex("FF FF FD 00 01 04 00 55 00 A1 0C"));
        let mut parser = Parser::default();
        let mut r = Received::default();
        let mut got = None;
        for b in hex("00 FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0") {
            if let Some(x) = parser.push(b, &mut r) {
                got = Some(x);
            }
        }
        assert_eq!(got, Some(Ok(())));
        assert_eq!((r.id, r.inst, r.error(), r.data()), (1, inst::STATUS, 0, &[0xA6, 0, 0, 0][..]));
        let mut bad = hex("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE");
        let mut got = None;
        for &b in &bad {
            if let Some(x) = parser.push(b, &mut r) {
                got = Some(x);
            }
        }
        assert_eq!(got, Some(Ok(())), "the second servo's reply of the sync read example");
        assert_eq!(i32::from_le_bytes(r.data().try_into().unwrap()), 2079);
        bad[10] ^= 1;
        let got: Vec<_> = bad.iter().filter_map(|&b| parser.push(b, &mut r)).collect();
        assert_eq!(got, vec![Err(PacketError::BadCrc)]);
    }

    #[test]
    fn ff_ff_fd_in_parameters_is_stuffed_and_unstuffed() {
        let mut p = Packet::default();
        p.write(1, 0x00FF, &[0xFF, 0xFD, 0x01]).unwrap();
        // address FF 00 then data FF FD: no FF FF FD (00 between). Now a real run:
        p.write(1, 0xFFFF, &[0xFD, 0x07]).unwrap();
        let b = p.bytes().to_vec();
        // 03 | FF FF FD (FD) 07: length = instruction 1 + stuffed parameters 5 + CRC 2.
        assert_eq!(&b[5..7], &[8, 0]);
        assert_eq!(&b[7..13], &[0x03, 0xFF, 0xFF, 0xFD, 0xFD, 0x07]);
        let mut parser = Parser::default();
        let mut r = Received::default();
        let res: Vec<_> = b.iter().filter_map(|&x| parser.push(x, &mut r)).collect();
        assert_eq!(res, vec![Ok(())]);
        assert_eq!(r.params(), &[0xFF, 0xFF, 0xFD, 0x07]);
    }

    #[test]
    fn bulk_read_lists_id_address_and_length_per_servo() {
        let mut p = Packet::default();
        let b = p.bulk_read(&[(1, 126, 2), (2, 132, 4)]).unwrap().bytes().to_vec();
        assert_eq!(&b[..8], &[0xFF, 0xFF, 0xFD, 0x00, 0xFE, 0x0D, 0x00, 0x92]);
        assert_eq!(&b[8..18], &[1, 126, 0, 2, 0, 2, 132, 0, 4, 0]);
        assert_eq!(u16::from_le_bytes([b[18], b[19]]), crc16(&b[..18]));
        assert_eq!(b.len(), 20);
    }

    #[test]
    fn wire_sizes_match_built_packets() {
        let mut p = Packet::default();
        assert_eq!(
            p.sync_write_i32(addr::GOAL_POSITION, &[1, 2, 3], &[1, 2, 3]).unwrap().bytes().len(),
            sync_write_bytes(3, 4)
        );
        assert_eq!(p.sync_read(addr::PRESENT_CURRENT, 10, &[1, 2, 3]).unwrap().bytes().len(), sync_read_bytes(3));
        assert_eq!(p.status(3, 0, &[0; 10]).unwrap().bytes().len(), status_bytes(10));
    }
}
