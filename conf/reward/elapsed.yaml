# r = -(clock advance since the previous decision); return = -(total completion time).
kind: elapsed
