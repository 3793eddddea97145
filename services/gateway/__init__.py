"""The sensor gateway: brings devices' sensors onto the bus — a simulated subject, a lab CSV
recording or hardware over a serial line protocol — per modality with its own sensor time and
sequence numbers, paced in real time, as fast as possible, or in lockstep with the motor."""
