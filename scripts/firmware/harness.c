/*
 * The simavr harness for `make firmware-check`: runs Makeblock's Firmware_for_MegaPi
 * ELF on simavr's emulated ATmega2560 at 16 MHz, puts UART0 (the MegaPi's USB serial
 * port) on a pseudo-terminal, and reports the DC motor outputs of the chip as the
 * firmware drives them: for each MegaPi DC motor port (1-4, 9-12), the PWM duty read
 * from the timer's compare register (or the pin level when the firmware has
 * disconnected the timer, as analogWrite does for 0 and 255) and the H-bridge
 * direction pins. Owned by the firmware check; not part of the roomba runtime.
 *
 * Usage: harness FIRMWARE.elf [--hold] [--fast]
 *   --hold  keep the chip in reset until "reset" arrives on stdin (the real board
 *           reboots when the host opens the port: DTR on the USB adapter's reset line)
 *   --fast  do not pace the simulation to the wall clock
 *
 * stdin, one command a line: "reset" (reboot the chip), "quit". End of file quits.
 * stdout, one record a line (simulated time in microseconds since power-on):
 *   pty PATH                       the pseudo-terminal to open as the serial port
 *   boot T                         the chip came out of reset
 *   motor T PORT DUTY DIR          a port's output changed: DUTY 0-255, DIR 1 (h1 high),
 *                                  -1 (h2 high), 0 (both low), 2 (both high: shoot-through)
 *   time T WALL_US RX TX           every 100 ms simulated: wall time since boot, bytes
 *                                  the chip's UART0 has received and sent
 *   crashed T                      the emulated core stopped
 */
#include <errno.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_uart.h>
#include <simavr/parts/uart_pty.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_io.h>
#include <simavr/sim_irq.h>
#include <simavr/sim_time.h>

#define F_CPU 16000000UL
/* Sampling period of the motor outputs, simulated: far shorter than the 9-byte frame
 * time at 115200 baud (~780 us), so no change is missed. */
#define SAMPLE_US 100
#define HEARTBEAT_US 100000

/* Data-space addresses on the ATmega2560 (avr-libc iom2560.h: _SFR_IO8(x) is x + 0x20). */
enum {
	PORTB = 0x25, PORTC = 0x28, PORTE = 0x2E, PORTF = 0x31, PORTG = 0x34,
	PORTH = 0x102, PORTL = 0x10B,
	TCCR0A = 0x44, OCR0B = 0x48,
	TCCR1A = 0x80, OCR1A = 0x88, OCR1B = 0x8A,
	TCCR3A = 0x90, OCR3A = 0x98,
	TCCR4A = 0xA0, OCR4A = 0xA8, OCR4B = 0xAA, OCR4C = 0xAC,
	TCCR2A = 0xB0, OCR2B = 0xB4,
};

struct pin { uint16_t port; uint8_t bit; };

/* One MegaPi DC motor port: the library's megapi_dc_Port[] table (MeMegaPi.h:
 * dir h1, dir h2, PWM pin) mapped through the Arduino Mega variant's pin tables. */
struct motor {
	int port;
	struct pin h1, h2, pwm;
	uint16_t tccra;  /* timer control register A of the PWM pin's timer */
	uint8_t com_bit; /* COMnx1: set when the compare output drives the pin */
	uint16_t ocr;    /* compare register (low byte) */
	int wide;        /* 16-bit timer */
};

static const struct motor MOTORS[] = {
	/* port h1 (D33)     h2 (D32)     pwm D11      timer1 A */
	{ 1, { PORTC, 4 }, { PORTC, 5 }, { PORTB, 5 }, TCCR1A, 7, OCR1A, 1 },
	/* port 2: D40 D41, pwm D7 = timer4 B */
	{ 2, { PORTG, 1 }, { PORTG, 0 }, { PORTH, 4 }, TCCR4A, 5, OCR4B, 1 },
	/* port 3: D47 D48, pwm D6 = timer4 A */
	{ 3, { PORTL, 2 }, { PORTL, 1 }, { PORTH, 3 }, TCCR4A, 7, OCR4A, 1 },
	/* port 4: A3 A2, pwm D4 = timer0 B */
	{ 4, { PORTF, 3 }, { PORTF, 2 }, { PORTG, 5 }, TCCR0A, 5, OCR0B, 0 },
	/* port 9: D35 D34, pwm D12 = timer1 B */
	{ 9, { PORTC, 2 }, { PORTC, 3 }, { PORTB, 6 }, TCCR1A, 5, OCR1B, 1 },
	/* port 10: D36 D37, pwm D8 = timer4 C */
	{ 10, { PORTC, 1 }, { PORTC, 0 }, { PORTH, 5 }, TCCR4A, 3, OCR4C, 1 },
	/* port 11: D42 D43, pwm D9 = timer2 B */
	{ 11, { PORTL, 7 }, { PORTL, 6 }, { PORTH, 6 }, TCCR2A, 5, OCR2B, 0 },
	/* port 12: A5 A4, pwm D5 = timer3 A */
	{ 12, { PORTF, 5 }, { PORTF, 4 }, { PORTE, 3 }, TCCR3A, 7, OCR3A, 1 },
};
#define NMOTORS (sizeof(MOTORS) / sizeof(MOTORS[0]))

static avr_t *avr;
static uart_pty_t pty;
static int last_duty[NMOTORS], last_dir[NMOTORS];
static uint64_t rx_bytes, tx_bytes;
static uint64_t boot_cycle;
static struct timespec boot_wall;
static int pace = 1;
static atomic_int want_reset, want_quit;

static int level(struct pin p) { return (avr->data[p.port] >> p.bit) & 1; }

static uint64_t sim_us(void) { return (avr->cycle - boot_cycle) / (F_CPU / 1000000); }

static uint64_t wall_us(void)
{
	struct timespec now;
	clock_gettime(CLOCK_MONOTONIC, &now);
	return (uint64_t)(now.tv_sec - boot_wall.tv_sec) * 1000000u +
	       (uint64_t)((now.tv_nsec - boot_wall.tv_nsec) / 1000);
}

static void sample(int force)
{
	for (size_t i = 0; i < NMOTORS; i++) {
		const struct motor *m = &MOTORS[i];
		int duty;
		if ((avr->data[m->tccra] >> m->com_bit) & 1) {
			duty = avr->data[m->ocr];
			if (m->wide)
				duty |= avr->data[m->ocr + 1] << 8;
		} else {
			duty = level(m->pwm) ? 255 : 0;
		}
		int h1 = level(m->h1), h2 = level(m->h2);
		int dir = h1 && h2 ? 2 : h1 ? 1 : h2 ? -1 : 0;
		if (force || duty != last_duty[i] || dir != last_dir[i]) {
			last_duty[i] = duty;
			last_dir[i] = dir;
			printf("motor %llu %d %d %d\n", (unsigned long long)sim_us(), m->port, duty, dir);
		}
	}
}

static avr_cycle_count_t sample_timer(avr_t *a, avr_cycle_count_t when, void *param)
{
	(void)a;
	(void)param;
	sample(0);
	uint64_t t = sim_us();
	if (t % HEARTBEAT_US < SAMPLE_US)
		printf("time %llu %llu %llu %llu\n", (unsigned long long)t,
		       (unsigned long long)wall_us(), (unsigned long long)rx_bytes,
		       (unsigned long long)tx_bytes);
	/* Pace to the wall clock: never more than 1 ms ahead of it. */
	if (pace) {
		uint64_t w = wall_us();
		if (t > w + 1000)
			usleep((useconds_t)(t - w));
	}
	return when + avr_usec_to_cycles(avr, SAMPLE_US);
}

static void count_rx(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value; (void)param;
	rx_bytes++;
}

static void count_tx(struct avr_irq_t *irq, uint32_t value, void *param)
{
	(void)irq; (void)value; (void)param;
	tx_bytes++;
}

static void *stdin_thread(void *param)
{
	(void)param;
	char line[64];
	while (fgets(line, sizeof(line), stdin)) {
		if (strncmp(line, "reset", 5) == 0)
			atomic_store(&want_reset, 1);
		else if (strncmp(line, "quit", 4) == 0)
			break;
	}
	atomic_store(&want_quit, 1);
	return NULL;
}

static void boot(void)
{
	boot_cycle = avr->cycle;
	clock_gettime(CLOCK_MONOTONIC, &boot_wall);
	printf("boot %llu\n", 0ULL);
	sample(1);
	avr_cycle_timer_cancel(avr, sample_timer, NULL);
	avr_cycle_timer_register_usec(avr, SAMPLE_US, sample_timer, NULL);
}

int main(int argc, char **argv)
{
	const char *elf = NULL;
	int hold = 0;
	for (int i = 1; i < argc; i++) {
		if (strcmp(argv[i], "--hold") == 0)
			hold = 1;
		else if (strcmp(argv[i], "--fast") == 0)
			pace = 0;
		else
			elf = argv[i];
	}
	if (!elf) {
		fprintf(stderr, "usage: %s FIRMWARE.elf [--hold] [--fast]\n", argv[0]);
		return 2;
	}
	/* Records go through a pipe to the test: one line at a time. */
	setvbuf(stdout, NULL, _IOLBF, 0);

	elf_firmware_t fw;
	memset(&fw, 0, sizeof(fw));
	if (elf_read_firmware(elf, &fw) != 0) {
		fprintf(stderr, "harness: cannot read %s\n", elf);
		return 1;
	}
	avr = avr_make_mcu_by_name("atmega2560");
	if (!avr) {
		fprintf(stderr, "harness: simavr has no atmega2560\n");
		return 1;
	}
	avr_init(avr);
	avr_load_firmware(avr, &fw);
	avr->frequency = F_CPU;
	/* The firmware samples the analog inputs; give the ADC its supply and reference. */
	avr->avcc = avr->aref = 5000;
	avr->log = LOG_ERROR;

	uart_pty_init(avr, &pty);
	uart_pty_connect(&pty, '0');
	printf("pty %s\n", pty.port[0].slavename);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT),
				count_rx, NULL);
	avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
				count_tx, NULL);

	pthread_t reader;
	pthread_create(&reader, NULL, stdin_thread, NULL);

	int running = !hold;
	if (running)
		boot();
	while (!atomic_load(&want_quit)) {
		if (atomic_exchange(&want_reset, 0)) {
			if (running)
				avr_reset(avr);
			running = 1;
			boot();
		}
		if (!running) {
			usleep(1000);
			continue;
		}
		int state = avr_run(avr);
		if (state == cpu_Done || state == cpu_Crashed) {
			printf("crashed %llu\n", (unsigned long long)sim_us());
			return 1;
		}
	}
	return 0;
}
