"""The encoder board: a microcontroller that counts the encoders and streams them over USB."""
