// FlX-finger sensor firmware for an Arduino Nano: both FSRs, framed and checksummed lines.
//
// Wiring: each FSR from 5 V to an analog pin, with a 4.7 kOhm resistor from that pin to GND
// (FSR 1 on A0, FSR 2 on A1). Serial at 115200 baud, 8N1.
//
// Device -> host, one line each (the format of hapticpose/drivers/flx/protocol.py):
//   $FLX,<seq>,<t_ms>,<raw1>,<raw2>,<base1>,<base2>*<CS>   a sample of both FSRs, 100 Hz
//   $FLXB,<base1>,<base2>,<reason>*<CS>                   baseline report: 0 boot, 1 zero, 2 query
//   $FLXI,<firmware>,<rate_hz>*<CS>                       identity, at boot and on request
// CS is the XOR of every byte between '$' and '*', as two upper-case hex digits.
//
// Host -> device: 'Z' zero the baseline now (the host does this with the fingers open),
// 'B' report the baseline, 'I' report identity. Each followed by '\n' (other bytes ignored).
//
// Unlike the original (rosserial at 9600 baud), this firmware NEVER zeroes on its own: the
// original zeroed 5 s after boot, and since opening the port resets the Arduino, a finger in
// contact at that moment biased every later reading. The baseline lives in EEPROM, is reported
// at boot, and changes only on the 'Z' command.

#include <EEPROM.h>

const uint8_t FSR_PINS[2] = {A0, A1};
const uint16_t FIRMWARE_VERSION = 100;
const uint16_t RATE_HZ = 100;                 // >= 50 Hz required by the host
const uint32_t PERIOD_US = 1000000UL / RATE_HZ;
const uint8_t OVERSAMPLE = 4;                  // ADC reads averaged per sample
const uint8_t ZERO_SAMPLES = 16;               // samples averaged by the zero command
const int EEPROM_MAGIC_ADDR = 0;               // 2 bytes magic, then 2 x uint16 baseline
const uint16_t EEPROM_MAGIC = 0xF17F;

uint16_t baseline[2] = {0, 0};
uint16_t seq = 0;
uint32_t next_us = 0;
char cmd = 0;

uint16_t readFsr(uint8_t k) {
  uint16_t sum = 0;
  for (uint8_t i = 0; i < OVERSAMPLE; i++) {
    sum += analogRead(FSR_PINS[k]);
  }
  return (sum + OVERSAMPLE / 2) / OVERSAMPLE;
}

// Sends "$<payload>*<CS>\n".
void sendLine(const char *payload) {
  uint8_t cs = 0;
  for (const char *p = payload; *p; p++) {
    cs ^= (uint8_t)*p;
  }
  char tail[5];
  snprintf(tail, sizeof(tail), "*%02X", cs);
  Serial.write('$');
  Serial.print(payload);
  Serial.print(tail);
  Serial.write('\n');
}

void reportBaseline(uint8_t reason) {
  char buf[40];
  snprintf(buf, sizeof(buf), "FLXB,%u,%u,%u", baseline[0], baseline[1], reason);
  sendLine(buf);
}

void reportIdentity() {
  char buf[32];
  snprintf(buf, sizeof(buf), "FLXI,%u,%u", FIRMWARE_VERSION, RATE_HZ);
  sendLine(buf);
}

void loadBaseline() {
  uint16_t magic;
  EEPROM.get(EEPROM_MAGIC_ADDR, magic);
  if (magic == EEPROM_MAGIC) {
    EEPROM.get(EEPROM_MAGIC_ADDR + 2, baseline[0]);
    EEPROM.get(EEPROM_MAGIC_ADDR + 4, baseline[1]);
    if (baseline[0] > 1023 || baseline[1] > 1023) {
      baseline[0] = baseline[1] = 0;
    }
  }
}

void zeroBaseline() {
  uint32_t sum[2] = {0, 0};
  for (uint8_t i = 0; i < ZERO_SAMPLES; i++) {
    sum[0] += readFsr(0);
    sum[1] += readFsr(1);
  }
  for (uint8_t k = 0; k < 2; k++) {
    baseline[k] = (sum[k] + ZERO_SAMPLES / 2) / ZERO_SAMPLES;
  }
  EEPROM.put(EEPROM_MAGIC_ADDR, EEPROM_MAGIC);
  EEPROM.put(EEPROM_MAGIC_ADDR + 2, baseline[0]);
  EEPROM.put(EEPROM_MAGIC_ADDR + 4, baseline[1]);
}

void handleCommands() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\n' || c == '\r') {
      if (cmd == 'Z') {
        zeroBaseline();
        reportBaseline(1);
      } else if (cmd == 'B') {
        reportBaseline(2);
      } else if (cmd == 'I') {
        reportIdentity();
      }
      cmd = 0;
    } else {
      cmd = c;
    }
  }
}

void setup() {
  Serial.begin(115200);
  loadBaseline();
  reportIdentity();
  reportBaseline(0);
  next_us = micros();
}

void loop() {
  handleCommands();
  uint32_t now = micros();
  if ((int32_t)(now - next_us) < 0) {
    return;
  }
  next_us += PERIOD_US;
  if ((int32_t)(now - next_us) > (int32_t)(10 * PERIOD_US)) {
    next_us = now + PERIOD_US;  // fell far behind (long command): resynchronise
  }
  uint16_t raw0 = readFsr(0);
  uint16_t raw1 = readFsr(1);
  char buf[64];
  snprintf(buf, sizeof(buf), "FLX,%u,%lu,%u,%u,%u,%u", seq, (unsigned long)millis(), raw0, raw1,
           baseline[0], baseline[1]);
  sendLine(buf);
  seq++;  // uint16_t: wraps at 65536 like the host expects
}
