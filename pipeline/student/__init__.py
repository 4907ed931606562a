"""The student side of the loop: SPD, the EMA teacher, training on label-store epochs."""
